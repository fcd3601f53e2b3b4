"""The receivers of one station daemon: what arrives on the peer's state key, the clock keys and the
operator's set-point key, screened, budgeted and handed to the tick (:class:`StampedInbox`,
:class:`SessionLink`, :class:`OperatorInbox`, all :class:`RawInbox`); :class:`StationTransport
<teleop.shared.runtime.station_transport.StationTransport>` declares them. See docs/SECURITY.md.

The receive path, and why a flood cannot starve it (the sizing argument): each subscription hands
its samples, stamped on arrival, to an :class:`~teleop.shared.runtime.transport.interface.ArrivalRing`
on the transport's own thread, which never waits (bounded, the oldest dropped and counted: the
**raw ring**). Before its MAC is checked a message has no identity (Zenoh's ``source_info`` is the
publisher's to set), so this stage is bounded per key only. Its receiver thread wakes on every push
and takes the whole ring; at most :data:`STATE_BUDGET_HZ` / :data:`CLOCK_BUDGET_HZ` messages a
second are screened (:class:`RxBudget`: a token bucket; beyond it the oldest of a batch are shed,
counted, the newest kept; nothing ever sleeps). Authenticated states of the adopted peer epoch then
go to a queue of their own (``inbox_capacity``, drop-oldest, ``inbox_overflow``) that only they can
fill and that the tick drains every period. A genuine sample is therefore lost to a key-less flood
only if ``F x stall > ring`` (``F`` the flood's rate, ``stall`` the time the receiver thread does
not run) or ``F > budget``. With :data:`STATE_RING` = :data:`CLOCK_RING` = 1024, ``F`` = 20 000/s
(the design flood) survives a 50 ms stall of the receiver thread, which is ``link_timeout``: a longer
one makes the station hold anyway (watchdog), and the age guard (daemon_tick.py) refuses what a
stall delayed. The budgets (50 000/s, ~5-10 % of a core at ~1-2 us a refusal) are 2.5 x that flood.

Threads and who owns what: **Zenoh's RX threads** (or the publisher's, on the memory hub) only push
into the raw rings; each **receiver thread** (``rx:<key>``, ``clock-rx``) owns its budget and its
counters (ints only it writes) and hands ``(t_arrival, item)`` to a bounded deque the tick thread
drains; a **polled** inbox (the peer's states with ``[station] receive = "tick"``, the default) has no
thread: the tick thread screens its raw ring at each drain and owns its budget and counters; the **clock threads** (``clock-tx``, ``clock-rx``) own the clock publisher, and use the
handshake, clock exchange and offset estimator under one lock (the handshake publishes an immutable
:class:`~teleop.shared.protocol.handshake.SessionView` the state receiver reads). A receiver (or the
clock sender) that stops on an exception leaves one line in ``failure`` (a str, written once).

Station time is ``time.perf_counter() + base()`` (``base``: the daemon's offset minus its origin,
one float); a receiver reads ``base`` once per batch and uses that snapshot for every time it
derives from it, so an origin that moves meanwhile cannot put two reads of one exchange on two clocks.
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any

from teleop.shared.core.operator_input import SetpointGate
from teleop.shared.histogram import Histogram, percentiles
from teleop.shared.protocol.clock import ClockSample, OffsetEstimator
from teleop.shared.protocol.handshake import ClockExchange, Handshake, SessionView
from teleop.shared.protocol.wire import (
    HELLO,
    PING,
    PONG,
    SCREEN_REASONS,
    VALUE_REASONS,
    Agreement,
    Authenticator,
    ClockMsg,
    DecodeError,
    HelloMsg,
    StateMsg,
    decode_screened,
    encode_clock,
    encode_hello,
    screen,
)
from teleop.shared.runtime.transport.interface import (
    Publisher,
    Subscriber,
    TransportClosedError,
)
from teleop.shared.side import Side

REJECT_REASONS = tuple(dict.fromkeys((*SCREEN_REASONS, *VALUE_REASONS)))

STATE_RING = 1024
"""Raw arrivals kept per state subscription (20 000 msg/s for 50 ms: see the module doc)."""
CLOCK_RING = 1024
"""Raw arrivals kept on the clock key (the same argument)."""
OPERATOR_RING = 256
"""Raw set-point arrivals kept (the operator sends ~100/s)."""
STATE_BUDGET_HZ = 50_000.0
"""Most state-key messages a receiver thread screens per second (the peer sends 1000)."""
CLOCK_BUDGET_HZ = 50_000.0
"""Most clock-key messages (HELLO, PING, PONG) screened per second (the peer sends ~60)."""
OPERATOR_BUDGET_HZ = 20_000.0
"""Most set-point messages screened per second (the operator sends ~50-100; MAC first, ~1-2 us each)."""
HELLO_CLOCK_SKEW_S = 2.0
"""How far the two hosts' wall clocks may differ [s]: a HELLO sent (by its counter) more than this
before this process started is of an earlier run, dropped unanswered (docs/SECURITY.md)."""


class RxBudget:
    """A token bucket of ``rate_hz`` screens a second (at most ``burst_s`` of them saved up): of a
    batch it lets the newest through and sheds the rest (``shed``, counted). It never sleeps: a
    flood beyond it costs samples, never the receiver's time (pure, the receiver thread's)."""

    __slots__ = ("rate_hz", "burst", "_tokens", "_t", "shed")

    def __init__(self, rate_hz: float, burst_s: float = 0.05) -> None:
        self.rate_hz = rate_hz
        self.burst = max(1.0, rate_hz * burst_s)
        self._tokens = self.burst
        self._t: float | None = None
        self.shed = 0

    def admit(self, batch: list[Any], now: float) -> list[Any]:
        """The newest entries of ``batch`` (oldest first) the budget allows at ``now`` (s)."""
        if self._t is not None:
            self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate_hz)
        self._t = now
        allowed = int(self._tokens)
        if len(batch) <= allowed:
            self._tokens -= len(batch)
            return batch
        self.shed += len(batch) - allowed
        self._tokens -= allowed
        return batch[len(batch) - allowed :] if allowed else []


def screen_and_decode(payload: bytes, auth: Authenticator, rejected: dict[str, int]) -> Any:
    """The message in ``payload``, screened first (length, header, MAC: nothing built before),
    then decoded; None when refused, the reason counted in ``rejected``."""
    reason = screen(payload, auth)
    if reason is not None:
        rejected[reason] += 1
        return None
    try:
        return decode_screened(payload)
    except DecodeError as exc:
        rejected[exc.reason if exc.reason in rejected else "type"] += 1
        return None


class RawInbox:
    """A receiver thread over ``subscriber``'s raw ring: it wakes on each arrival, takes the ring,
    lets the newest through its budget (:class:`RxBudget`), and queues what :meth:`_accept` returns
    as ``(t_arrival, item)`` (station time, s, stamped on arrival) in a bounded deque (``capacity``:
    the oldest go, counted in ``overflow``) the tick drains. Here ``item`` is the payload as received
    (the operator's set-points, not wire messages). ``base``: station time minus ``perf_counter``
    (s). An end of the subscription is a loss (``lost``) unless :meth:`close` ended it; an
    exception raised while handling a message stops the receiver (``failure``: one line, said by
    the daemon; it counts in ``errors``): the station then holds and its daemon exits 1.
    ``name``: the thread's; ``what``: how the failure line names it.
    """

    def __init__(self, subscriber: Subscriber, base: Callable[[], float], capacity: int,
                 budget_hz: float = STATE_BUDGET_HZ, *, name: str = "", what: str = "receiver",
                 polled: bool = False) -> None:  # fmt: skip
        self._queue: collections.deque[tuple[float, Any]] = collections.deque(maxlen=capacity)
        self.polled = polled  # no thread: :meth:`drain` screens what the raw ring holds, on the caller's thread
        self._sub = subscriber
        self._base = base
        self.received = 0
        self.overflow = 0
        self.errors = 0
        self.failure: str | None = None
        self.budget = RxBudget(budget_hz)
        self.closing = False
        self.lost = False
        self.what = what
        self._thread = threading.Thread(target=self._run, name=name or f"rx:{subscriber.key}", daemon=True)
        if not polled:
            self._thread.start()

    def _accept(self, payload: bytes, t: float, base: float) -> Any:
        """What to queue for ``payload``, arrived at station time ``t`` (s; ``base`` the snapshot it
        was derived with; receiver thread), None to drop it."""
        return payload

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # a bug, or a clock gone wrong: never silent
            self.errors += 1
            self.failure = (f"the {self.what} ({self._thread.name}) stopped: {type(exc).__name__}: {exc}; "
                            "the station holds")  # fmt: skip

    def _loop(self) -> None:
        ring = self._sub.ring
        while True:
            ring.wait(0.1)
            if not self._screen():
                if self.closing:
                    return
                if ring.closed or self._sub.closed:
                    self.lost = True
                    return

    def _screen(self) -> bool:
        """Screen what the raw ring holds now (the budget first) into the queue; False if it held nothing."""
        batch = self._sub.ring.take()
        if not batch:
            return False
        queue, accept = self._queue, self._accept
        cap = queue.maxlen or 0
        self.received += len(batch)
        base = self._base()  # one snapshot for the whole batch
        for t_perf, payload in self.budget.admit(batch, time.perf_counter()):
            t = t_perf + base
            item = accept(payload, t, base)
            if item is None:
                continue
            if len(queue) >= cap:
                self.overflow += 1
            queue.append((t, item))
        return True

    def _poll(self) -> None:
        """:meth:`_loop`'s work once, on the caller's thread (polled); a failure is kept as the thread's would be."""
        if self.failure is not None or self.lost:
            return
        try:
            if not self._screen() and (self._sub.ring.closed or self._sub.closed) and not self.closing:
                self.lost = True
        except Exception as exc:  # a bug, or a clock gone wrong: never silent
            self.errors += 1
            self.failure = (f"the {self.what} ({self._thread.name}, polled by the tick thread) stopped: "
                            f"{type(exc).__name__}: {exc}; the station holds")  # fmt: skip

    @property
    def native_id(self) -> int | None:
        """The receiver thread's kernel thread id (for its scheduling policy; None when polled)."""
        return None if self.polled else self._thread.native_id

    @property
    def ring_counts(self) -> dict[str, int]:
        """The raw ring's and the budget's figures: ``arrived``, ``ring_dropped``, ``shed``, and
        ``pending``: arrived, not screened yet (a polled ring's arrivals after the last tick's drain)."""
        arrived, dropped, pending = self._sub.ring.counts()
        return {"arrived": arrived, "ring_dropped": dropped, "shed": self.budget.shed, "pending": pending}

    def drain(self) -> list[tuple[float, Any]]:
        """Everything let through since the last drain, oldest first (tick thread; polled, screened now)."""
        if self.polled:
            self._poll()
        queue = self._queue
        return [queue.popleft() for _ in range(len(queue))]  # appends meanwhile wait for the next drain

    def close(self) -> None:
        self.closing = True
        self._sub.close()
        if not self.polled:
            self._thread.join(timeout=1.0)


class StampedInbox(RawInbox):
    """The peer's states: each payload screened (length, header bytes, MAC under the run key of
    ``session()``: nothing built before), decoded, and queued only if a state of the peer's side, of the
    scenario's ``dof`` and of the epoch the handshake adopted. The rest is counted: by reason in
    ``rejected`` (``mac``: forged, or of another run), ``unpaired`` (before any adoption, or an
    authentic state of an epoch not adopted) or ``stale_epoch`` (a replaced epoch).
    """

    def __init__(self, subscriber: Subscriber, base: Callable[[], float], capacity: int, *,
                 peer_code: int, session: Callable[[], SessionView],
                 budget_hz: float = STATE_BUDGET_HZ, dof: int | None = None, polled: bool = False) -> None:  # fmt: skip
        self._peer_code = peer_code
        self._dof = dof
        self._session = session
        self.unpaired = 0
        self.stale_epoch = 0
        self.authenticated = 0  # passed the MAC (any epoch)
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        super().__init__(subscriber, base, capacity, budget_hz, what="state receiver", polled=polled)

    def _accept(self, payload: bytes, t: float, base: float) -> StateMsg | None:
        view = self._session()
        if view.run_auth is None:  # nothing adopted: no key to check it with, nothing to use it for
            self.unpaired += 1
            return None
        msg = screen_and_decode(payload, view.run_auth, self.rejected)
        if msg is None:
            return None
        self.authenticated += 1
        if type(msg) is not StateMsg:
            reason = "kind"
        elif msg.side != self._peer_code:
            reason = "side"
        elif self._dof is not None and len(msg.q) != self._dof:
            reason = "dof"
        else:
            if msg.epoch == view.peer_epoch:
                return msg
            if msg.epoch in view.stale:
                self.stale_epoch += 1
            else:
                self.unpaired += 1
            return None
        self.rejected[reason] += 1
        return None


class OperatorInbox(RawInbox):
    """The operator's set-points: each payload checked by ``gate`` (MAC, JSON, t window, order, rate,
    inverse kinematics: :class:`~teleop.shared.core.operator_input.SetpointGate`) here, on the
    receiver thread; only ready joint set-points ``(t_arrival, q)`` are queued for the tick."""

    def __init__(self, subscriber: Subscriber, base: Callable[[], float], capacity: int, *, gate: SetpointGate,
                 wall: Callable[[], float] = time.time) -> None:  # fmt: skip
        self.gate = gate
        self._wall = wall
        super().__init__(subscriber, base, capacity, OPERATOR_BUDGET_HZ, name="rx:operator", what="operator receiver")

    def _accept(self, payload: bytes, t: float, base: float) -> Any:
        return self.gate.offer(payload, t, self._wall())


class SessionLink(RawInbox):
    """The handshake and the clock exchange with the peer, on the clock keys: ``clock-tx`` sends a
    HELLO beacon and (once the peer is adopted) a PING every period; ``clock-rx`` (the receiver
    thread of this :class:`RawInbox`, which queues nothing) screens what arrives (HELLOs under the
    pair's key, PINGs and PONGs under the run key), answers HELLOs and PINGs, and adds each PONG
    matching a PING of ours to the offset estimator (``peer_clock - own_clock``, s). A PONG whose
    PING was sent under another ``base`` (the origin moved between them) is not used
    (``origin_moved``): its times would mix two clocks. Each PONG used also books its round trip,
    the peer's turnaround excluded, in ``rtt_us`` (a histogram, us; in ``status()["clock"]``)."""

    def __init__(self, publisher: Publisher, subscriber: Subscriber, side: str, base: Callable[[], float], *,
                 epoch: int, rate_hz: float, auth: Authenticator, agreement: Agreement) -> None:  # fmt: skip
        code = Side(side).code
        self.period = 1.0 / rate_hz
        self.auth = auth
        self.wall = time.time  # the wall clock (s): HELLO counters, and "older than this process"
        self.handshake = Handshake(code, epoch, agreement, auth=auth,
                                   not_before_us=int((self.wall() - HELLO_CLOCK_SKEW_S) * 1e6))  # fmt: skip
        self.exchange = ClockExchange(code, epoch, answer_rate_hz=max(100.0, 5.0 * rate_hz))
        self.estimator = OffsetEstimator(window=64, keep=8)
        self._lock = threading.Lock()  # handshake, exchange, estimator, _ping_base
        self._ping_base: collections.OrderedDict[int, float] = collections.OrderedDict()  # seq -> base
        self.samples = 0
        self.origin_moved = 0
        self.rtt_us = Histogram()  # each matched PING/PONG's round trip, the peer's turnaround excluded (us)
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self._pub = publisher
        self._stop = threading.Event()
        super().__init__(subscriber, base, 1, CLOCK_BUDGET_HZ, name="clock-rx", what="clock receiver")
        self._tx = threading.Thread(target=self._send, name="clock-tx", daemon=True)
        self._tx.start()

    def session(self) -> SessionView:
        """What the handshake established (one immutable object; any thread)."""
        return self.handshake.view

    def _send(self) -> None:
        try:
            self._send_loop()
        except Exception as exc:  # as loud as a receiver's: the daemon holds and exits 1 (``failure``)
            self.failure = self.failure or (f"the clock sender (clock-tx) stopped: {type(exc).__name__}: {exc}; "
                                            "the station holds")  # fmt: skip

    def _send_loop(self) -> None:
        auth = self.auth
        while True:
            base = self._base()
            t0 = time.perf_counter() + base
            with self._lock:
                hello = self.handshake.beacon(self.wall())
                run_auth = self.handshake.view.run_auth
                ping = self.exchange.ping(t0) if run_auth is not None and t0 >= 0.0 else None
                if ping is not None:
                    self._ping_base[ping.seq] = base
                    while len(self._ping_base) > self.exchange.outstanding:
                        self._ping_base.popitem(last=False)
            try:  # the wire refuses t < 0: station time starts at the agreed origin
                self._pub.put(encode_hello(hello, auth))
                if ping is not None and run_auth is not None:
                    self._pub.put(encode_clock(ping, run_auth))
            except TransportClosedError:
                return
            if self._stop.wait(self.period):
                return

    def _accept(self, payload: bytes, t_arrival: float, base: float) -> None:
        auth = self.auth
        if len(payload) > 5 and payload[5] != HELLO:  # a PING or PONG: under the run key, once there is one
            run_auth = self.handshake.view.run_auth
            if run_auth is None:
                with self._lock:
                    self.exchange.counters["unpaired"] += 1
                return None
            auth = run_auth
        msg = screen_and_decode(payload, auth, self.rejected)
        if msg is None:
            return None
        reply: bytes | None = None
        if isinstance(msg, HelloMsg):
            with self._lock:
                before = self.handshake.peer_epoch
                answer = self.handshake.on_hello(msg, t_arrival, self.wall())
                if self.handshake.peer_epoch != before:  # a new peer process, a new clock: no estimate
                    self.estimator.reset()  # until its PONGs (the age guard refuses everything meanwhile)
            reply = None if answer is None else encode_hello(answer, auth)
        elif isinstance(msg, ClockMsg) and msg.kind == PING:
            if t_arrival < 0.0:
                return None
            t_answer = max(t_arrival, time.perf_counter() + base)  # the same snapshot: t2 >= t1 >= 0
            with self._lock:
                pong = self.exchange.answer(msg, self.handshake.peer_epoch, t_arrival, t_answer)
            reply = None if pong is None else encode_clock(pong, auth)
        elif isinstance(msg, ClockMsg) and msg.kind == PONG:
            with self._lock:
                if self.exchange.on_pong(msg):
                    if self._ping_base.pop(msg.seq, base) != base:
                        self.origin_moved += 1
                    else:
                        sample = ClockSample(msg.t0, msg.t1, msg.t2, t_arrival)
                        if self.estimator.add(sample):
                            self.rtt_us.add(max(sample.delay, 0.0) * 1e6)
                        self.samples += 1
        else:
            self.rejected["kind"] += 1
        if reply is not None:
            with contextlib.suppress(TransportClosedError):  # closing: the receiver ends at its next take
                self._pub.put(reply)
        return None

    def estimate(self) -> tuple[float, float] | None:
        """(offset peer - own, uncertainty) in seconds, or None before any sample."""
        with self._lock:  # iterating the deque while the receiver appends raises RuntimeError
            return self.estimator.estimate()

    def status(self) -> dict[str, Any]:
        """The handshake's and the clock exchange's figures (copies, under the lock)."""
        with self._lock:
            hs = self.handshake
            return {
                "peer_epoch": hs.peer_epoch,
                "peer_adopted_us": hs.peer_adopted_us,
                "adopted_at_s": hs.adopted_at,
                "stale_epochs": len(hs.view.stale),
                "mismatch": list(hs.mismatch),
                "peer_agreement": None if hs.peer_agreement is None else hs.peer_agreement.as_dict(),
                "handshake": dict(hs.counters),
                "clock": dict(self.exchange.counters) | {"rtt_us": percentiles(self.rtt_us) | {"n": self.rtt_us.count}},
            }

    def close(self) -> None:
        self.closing = True
        self._stop.set()
        self._tx.join(timeout=1.0)  # the sender first: undeclaring a publisher inside its put() fails
        self._pub.close()
        super().close()
