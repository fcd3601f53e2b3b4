"""The network side of one station daemon, behind one object: :class:`StationTransport`.

It carries everything a station daemon exchanges with its peer, over any
:class:`teleop.shared.runtime.transport.interface.TransportLike` (Zenoh, or the in-memory hub of the tests), every
message tagged and checked under the pair's :class:`~teleop.shared.protocol.wire.Authenticator`:

* the peer's states, screened (length, header, MAC: no object built for what fails),
  decoded, let through only for the epoch the handshake adopted, and stamped on arrival by a
  receiver thread (:class:`StampedInbox`);
* this station's own states (:meth:`StationTransport.publish`);
* on the clock key, outside the delay emulation (:class:`SessionLink`): the session handshake
  (HELLO, :class:`teleop.shared.protocol.handshake.Handshake`: who the peer is, and whether it runs what we
  run) and the NTP-style clock exchange tied to its questions (:class:`~teleop.shared.protocol.handshake.ClockExchange`);
* liveliness: this station's token, and whether the peer's token vanished;
* this station's status record (:meth:`StationTransport.publish_status`, once a second) and,
  on a local station driven from outside, the operator's set-points (a raw stamped inbox,
  :class:`RawInbox`, :meth:`~StationTransport.drain_operator`; that key is the operator
  certificate's under the access rules) and the feedback sent back to the operator.

Threads and who owns what:

* the **caller of** :meth:`StationTransport.drain`, :meth:`~StationTransport.publish` and
  :meth:`~StationTransport.peer_alive` (the daemon's tick thread) owns the publisher, the
  liveliness watch and the "seen the peer's token" flag;
* the **receiver thread** (``rx:...``) owns the state subscriber; it hands ``(t_arrival,
  StateMsg)`` to a bounded deque (appends and pops are atomic), and its counters are ints
  (in a dict whose keys are all there from the start) only it writes;
* the **clock threads** (``clock-tx``: beacons and pings; ``clock-rx``: HELLO, PING, PONG)
  own the clock publisher and subscriber; the handshake, the clock exchange and the offset
  estimator are used under one lock; the handshake publishes what it established as one
  immutable :class:`~teleop.shared.protocol.handshake.SessionView`, which the receiver thread reads;
* the **operator receiver thread** (``rx:.../operator/setpoint``, only with
  ``operator=True``) owns that subscriber, as the receiver thread owns the state's; the tick
  thread drains it (:meth:`~StationTransport.drain_operator`);
* the **supervisor** (the asyncio main loop) owns the status and feedback publishers
  (:meth:`~StationTransport.publish_status`, :meth:`~StationTransport.publish_feedback`);
* :meth:`~StationTransport.open` and :meth:`~StationTransport.close` belong to the thread
  that runs the daemon's lifecycle (the asyncio main loop), before the tick starts and after
  it has ended.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from typing import Any

from teleop.shared.config import ConfigError
from teleop.shared.protocol.clock import ClockSample, OffsetEstimator
from teleop.shared.protocol.handshake import ClockExchange, Handshake, SessionView
from teleop.shared.protocol.wire import (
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
    TransportLike,
    clock_key,
    liveliness_key,
    operator_key,
    state_key,
    status_key,
)
from teleop.shared.side import SIDES, Side

REJECT_REASONS = tuple(dict.fromkeys((*SCREEN_REASONS, *VALUE_REASONS)))

STATE_BUDGET_HZ = 10_000.0
"""Most state-key messages a receiver thread handles per second (the peer sends 1000)."""
CLOCK_BUDGET_HZ = 2_000.0
"""Most clock-key messages (HELLO, PING, PONG) handled per second (the peer sends ~60)."""


class RxBudget:
    """Caps the messages a receiver thread handles: ``rate_hz``, counted per 1 ms slot.

    A flood costs the process at most that many screenings a second (~1-5 us each: a few
    per cent of a core, and so a bounded share of the tick's GIL time); beyond it the thread
    sleeps out the slot and the transport's bounded buffer drops the oldest messages, genuine
    ones included (loss the link counts), never ticks. ``throttled_s``: time spent so.
    """

    __slots__ = ("per_slot", "slot_s", "_start", "_count", "throttled_s")

    def __init__(self, rate_hz: float, slot_s: float = 0.001) -> None:
        self.per_slot = max(1, round(rate_hz * slot_s))
        self.slot_s = slot_s
        self._start = -1e18
        self._count = 0
        self.throttled_s = 0.0

    def spend(self) -> None:
        """Book one message; sleep out the slot when it is used up."""
        now = time.perf_counter()
        if now - self._start >= self.slot_s:
            self._start = now
            self._count = 0
        self._count += 1
        if self._count >= self.per_slot:
            pause = self._start + self.slot_s - now
            if pause > 0.0:
                self.throttled_s += pause
                time.sleep(pause)


class StartupError(RuntimeError):
    """The daemon could not start (a port in use, a certificate that does not load, ...).

    ``str(exc)`` is one line naming the cause and the fix.
    """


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


class _Receiver:
    """What both receiver threads share: a bounded deque the tick drains, the counters the
    thread alone writes, the budget, and a close that is not taken for a loss.

    Subclasses set up their own fields, then call :meth:`_start`, and implement ``_run``.
    """

    _queue: collections.deque[Any]

    def _init_receiver(
        self, subscriber: Subscriber, clock: Callable[[], float], capacity: int, budget_hz: float
    ) -> None:
        self._queue = collections.deque(maxlen=capacity)
        self._sub = subscriber
        self._clock = clock
        self.received = 0
        self.overflow = 0
        self.budget = RxBudget(budget_hz)
        self.closing = False  # set by close(): an end of the subscription after it is not a loss
        self.lost = False  # the subscription ended while nobody was closing it
        self._thread = threading.Thread(target=self._run, name=f"rx:{subscriber.key}", daemon=True)

    def _run(self) -> None:
        raise NotImplementedError

    @property
    def native_id(self) -> int | None:
        """The receiver thread's kernel thread id (for its scheduling policy)."""
        return self._thread.native_id

    def drain(self) -> list[Any]:
        """Everything let through since the last drain, oldest first (tick thread)."""
        queue = self._queue
        out = []
        while queue:
            out.append(queue.popleft())
        return out

    def close(self) -> None:
        self.closing = True
        self._sub.close()
        self._thread.join(timeout=1.0)


class StampedInbox(_Receiver):
    """A receiver thread blocking on a subscriber; the tick drains ``(t_arrival, StateMsg)``.

    Each payload is screened (:func:`teleop.shared.protocol.wire.screen`: length, header bytes, MAC) before
    anything is built, then decoded; only a state of the peer's side, with the scenario's number
    of joints (``dof``: any other is counted as ``rejected["dof"]``, never run) and of the epoch the
    handshake adopted (``session()``) is queued. The rest is counted by reason
    (``rejected``), or as ``unpaired`` (an authentic state of an epoch not adopted: before the
    handshake, or forged by a key holder) or ``stale_epoch`` (a replaced epoch).

    The deque is bounded (``capacity``): when the tick falls behind, the oldest samples go,
    and are counted in ``overflow``. At most ``budget_hz`` messages a second are handled
    (:class:`RxBudget`).
    """

    def __init__(self, subscriber: Subscriber, clock: Callable[[], float], capacity: int, *,
                 auth: Authenticator, peer_code: int, session: Callable[[], SessionView],
                 budget_hz: float = STATE_BUDGET_HZ, dof: int | None = None) -> None:  # fmt: skip
        self._init_receiver(subscriber, clock, capacity, budget_hz)
        self._auth = auth
        self._peer_code = peer_code
        self._dof = dof
        self._session = session
        self.unpaired = 0
        self.stale_epoch = 0
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self._thread.start()

    def _run(self) -> None:
        recv, clock, queue, auth = self._sub.recv, self._clock, self._queue, self._auth
        rejected, peer, session, spend = self.rejected, self._peer_code, self._session, self.budget.spend
        dof = self._dof
        cap = queue.maxlen or 0
        while True:
            try:
                payload = recv()
            except TransportClosedError:
                self.lost = not self.closing
                return
            t = clock()
            self.received += 1
            spend()
            msg = screen_and_decode(payload, auth, rejected)
            if msg is None:
                continue
            if type(msg) is not StateMsg:
                rejected["kind"] += 1
                continue
            if msg.side != peer:
                rejected["side"] += 1
                continue
            if dof is not None and len(msg.q) != dof:
                rejected["dof"] += 1
                continue
            view = session()
            if msg.epoch != view.peer_epoch:
                if msg.epoch in view.stale:
                    self.stale_epoch += 1
                else:
                    self.unpaired += 1
                continue
            if len(queue) >= cap:
                self.overflow += 1
            queue.append((t, msg))


class RawInbox(_Receiver):
    """A receiver thread handing ``(t_arrival, bytes)`` as received to a bounded deque (the
    operator's set-points, not wire messages: their key is the operator certificate's)."""

    def __init__(self, subscriber: Subscriber, clock: Callable[[], float], capacity: int) -> None:
        self._init_receiver(subscriber, clock, capacity, STATE_BUDGET_HZ)
        self._thread.start()

    def _run(self) -> None:
        recv, clock, queue, spend = self._sub.recv, self._clock, self._queue, self.budget.spend
        cap = queue.maxlen or 0
        while True:
            try:
                payload = recv()
            except TransportClosedError:
                self.lost = not self.closing
                return
            t = clock()
            spend()
            if len(queue) >= cap:
                self.overflow += 1
            queue.append((t, payload))
            self.received += 1


class SessionLink:
    """The handshake and the clock exchange with the peer, on the clock keys (two threads).

    ``clock-tx`` sends a HELLO beacon and (once the peer is adopted) a PING every period;
    ``clock-rx`` screens what arrives (length, header, MAC), answers HELLOs and PINGs within
    their budgets, and adds each PONG that matches a PING of ours to the offset estimator
    (``peer_clock - own_clock``, s).
    """

    def __init__(self, publisher: Publisher, subscriber: Subscriber, side: str, clock: Callable[[], float], *,
                 epoch: int, rate_hz: float, auth: Authenticator, agreement: Agreement) -> None:  # fmt: skip
        self.side_code = Side(side).code
        self.epoch = epoch
        self.clock = clock
        self.period = 1.0 / rate_hz
        self.auth = auth
        self.handshake = Handshake(self.side_code, epoch, agreement)
        self.exchange = ClockExchange(self.side_code, epoch, answer_rate_hz=max(100.0, 5.0 * rate_hz))
        self.estimator = OffsetEstimator(window=64, keep=8)
        self._lock = threading.Lock()  # handshake, exchange, estimator
        self.samples = 0
        self.received = 0
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.budget = RxBudget(CLOCK_BUDGET_HZ)
        self.lost = False  # the exchange's subscription ended while nobody was closing it
        self._pub = publisher
        self._sub = subscriber
        self._stop = threading.Event()
        self._rx = threading.Thread(target=self._receive, name="clock-rx", daemon=True)
        self._tx = threading.Thread(target=self._send, name="clock-tx", daemon=True)
        self._rx.start()
        self._tx.start()

    def session(self) -> SessionView:
        """What the handshake established (one immutable object; any thread)."""
        return self.handshake.view

    def _send(self) -> None:
        auth = self.auth
        while True:
            t0 = self.clock()
            with self._lock:
                hello = self.handshake.beacon()
                ping = self.exchange.ping(t0) if self.handshake.peer_epoch and t0 >= 0.0 else None
            try:  # the wire refuses t < 0: station time starts at the agreed origin
                self._pub.put(encode_hello(hello, auth))
                if ping is not None:
                    self._pub.put(encode_clock(ping, auth))
            except TransportClosedError:
                return
            if self._stop.wait(self.period):
                return

    def _receive(self) -> None:
        recv, auth, rejected, spend = self._sub.recv, self.auth, self.rejected, self.budget.spend
        while not self._stop.is_set():
            try:
                payload = recv()
            except TransportClosedError:
                self.lost = not self._stop.is_set()
                return
            t_arrival = self.clock()
            self.received += 1
            spend()
            msg = screen_and_decode(payload, auth, rejected)
            if msg is None:
                continue
            reply: bytes | None = None
            if isinstance(msg, HelloMsg):
                with self._lock:
                    answer = self.handshake.on_hello(msg, t_arrival)
                reply = None if answer is None else encode_hello(answer, auth)
            elif isinstance(msg, ClockMsg) and msg.kind == PING:
                if t_arrival < 0.0:
                    continue
                with self._lock:
                    pong = self.exchange.answer(msg, self.handshake.peer_epoch, t_arrival, self.clock())
                reply = None if pong is None else encode_clock(pong, auth)
            elif isinstance(msg, ClockMsg) and msg.kind == PONG:
                with self._lock:
                    if self.exchange.on_pong(msg):
                        self.estimator.add(ClockSample(msg.t0, msg.t1, msg.t2, t_arrival))
                        self.samples += 1
            else:
                rejected["kind"] += 1
            if reply is not None:
                try:
                    self._pub.put(reply)
                except TransportClosedError:
                    return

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
                "clock": dict(self.exchange.counters),
            }

    def close(self) -> None:
        self._stop.set()
        self._tx.join(timeout=1.0)  # the sender first: undeclaring a publisher inside its put() fails
        self._pub.close()
        self._sub.close()
        self._rx.join(timeout=1.0)


def explain_open_error(exc: BaseException, transport: TransportLike, side: str) -> str:
    """One line for a transport that would not open: the cause and what to do about it."""
    text = str(exc)
    config = getattr(transport, "config", None)
    listen = list(getattr(config, "listen", ()) or ())
    if "Address already in use" in text:
        where = next((e for e in listen if e.split("/", 1)[-1] in text), listen[0] if listen else "its endpoint")
        return (f"cannot listen on {where}: address already in use "
                f"(is another teleop-{side} or teleop-demo running? pick another with --listen)")  # fmt: skip
    if "Can not create a new TCP listener" in text or "listener" in text.lower():
        return f"cannot listen on {', '.join(listen) or 'the configured endpoint'}: {text.split(' at /')[0]}"
    first = text.split(" at /")[0].strip() or type(exc).__name__
    return f"cannot open the Zenoh session: {first} (check --listen/--connect, --config and the TLS files)"


class StationTransport:
    """The peer link of one station daemon over an injected transport (see the module doc).

    Args:
        transport: a closed :class:`~teleop.shared.runtime.transport.interface.TransportLike`; :meth:`open` opens it
            and :meth:`close` closes it.
        session: the experiment's session name (the second chunk of every key).
        side: ``"local"`` or ``"remote"``: this station.
        clock: station time (s), used for arrival stamps and clock messages.
        epoch: this process's epoch (clock messages carry it).
        clock_sync_hz: ping and HELLO beacon rate of the clock key (Hz).
        inbox_capacity: bounded receive queue (messages).
        auth: the pair's authenticator (every message out is tagged, every one in checked).
        agreement: what this station runs (the handshake refuses a peer that differs).
        operator: also subscribe to the external operator's set-points (a local station
            with ``--operator zenoh``) and declare the feedback publisher.
    """

    def __init__(self, transport: TransportLike, *, session: str, side: str, clock: Callable[[], float],
                 epoch: int, clock_sync_hz: float, inbox_capacity: int, auth: Authenticator,
                 agreement: Agreement, operator: bool = False) -> None:  # fmt: skip
        if side not in SIDES:
            raise ConfigError("side", f"must be local or remote, got {side!r}")
        self.transport = transport
        self.session = session
        self.side = side
        self.peer = "remote" if side == "local" else "local"
        self.clock = clock
        self.epoch = epoch
        self.clock_sync_hz = clock_sync_hz
        self.inbox_capacity = inbox_capacity
        self.auth = auth
        self.agreement = agreement
        self._publisher: Publisher | None = None
        self._inbox: StampedInbox | None = None
        self._clock_sync: SessionLink | None = None
        self._token: Any = None
        self._watch: Any = None
        self._peer_seen = False
        self.operator = operator
        self._status_pub: Publisher | None = None
        self._operator_inbox: RawInbox | None = None
        self._feedback_pub: Publisher | None = None

    def open(self) -> StationTransport:
        """Open the transport and declare everything; raises :class:`StartupError`."""
        try:
            self.transport.open()
        except Exception as exc:
            raise StartupError(explain_open_error(exc, self.transport, self.side)) from exc
        try:
            t, name = self.transport, self.session
            self._publisher = t.publisher(state_key(name, self.side))
            self._clock_sync = SessionLink(
                t.publisher(clock_key(name, self.side)), t.subscriber(clock_key(name, self.peer)),
                self.side, self.clock, epoch=self.epoch, rate_hz=self.clock_sync_hz, auth=self.auth,
                agreement=self.agreement,
            )  # fmt: skip
            self._inbox = StampedInbox(t.subscriber(state_key(name, self.peer), 4 * self.inbox_capacity),
                                       self.clock, self.inbox_capacity, auth=self.auth,
                                       peer_code=Side(self.peer).code, session=self._clock_sync.session,
                                       dof=self.agreement.dof)  # fmt: skip
            self._token = t.declare_token(liveliness_key(name, self.side))
            self._watch = t.watch_liveliness(liveliness_key(name, self.peer))
            self._status_pub = t.publisher(status_key(name, self.side), priority="data_low", express=False)
            if self.operator:
                self._operator_inbox = RawInbox(t.subscriber(operator_key(name, "setpoint"), 256), self.clock, 64)
                self._feedback_pub = t.publisher(operator_key(name, "feedback"), priority="interactive_low")
        except Exception as exc:
            self.close()
            raise StartupError(f"cannot declare the station's keys: {exc}") from exc
        return self

    # tick thread ------------------------------------------------------------------------------
    def drain(self) -> list[tuple[float, StateMsg]]:
        """The peer's states let through since the last call, with arrival times (s)."""
        assert self._inbox is not None, "open() first"
        return self._inbox.drain()

    def publish(self, payload: bytes) -> None:
        """Send one of this station's state messages (never blocks; dropped under congestion)."""
        assert self._publisher is not None, "open() first"
        self._publisher.put(payload)

    def peer_alive(self) -> bool:
        """False once the peer's liveliness token was seen and then vanished.

        Before the first sighting the watchdog on message arrival decides alone (a network or
        access rule that hides tokens must not keep the stations from coupling).
        """
        alive = bool(self._watch is not None and self._watch.alive)
        self._peer_seen = self._peer_seen or alive
        return alive or not self._peer_seen

    def drain_operator(self) -> list[tuple[float, bytes]]:
        """The operator's set-point payloads since the last call, with arrival times (s)."""
        return [] if self._operator_inbox is None else self._operator_inbox.drain()

    # supervisor ---------------------------------------------------------------------------------
    def publish_status(self, payload: bytes) -> None:
        """Publish this station's status record (never blocks; dropped under congestion)."""
        if self._status_pub is not None:
            self._status_pub.put(payload)

    def publish_feedback(self, payload: bytes) -> None:
        """Send the operator its feedback (felt torque, mode); no-op without ``operator``."""
        if self._feedback_pub is not None:
            self._feedback_pub.put(payload)

    def receiver_thread_ids(self) -> list[int]:
        """Kernel thread ids of the state receiver thread (for its scheduling policy)."""
        tid = None if self._inbox is None else self._inbox.native_id
        return [] if tid is None else [tid]

    # any thread -------------------------------------------------------------------------------
    @property
    def lost(self) -> bool:
        """The transport ended under the station (a receive thread's subscription closed)."""
        return bool(
            (self._inbox is not None and self._inbox.lost) or (self._clock_sync is not None and self._clock_sync.lost)
        )

    def clock_estimate(self) -> tuple[float, float] | None:
        """(peer clock minus own clock, uncertainty) in seconds, or None before any exchange."""
        return None if self._clock_sync is None else self._clock_sync.estimate()

    def counters(self) -> dict[str, Any]:
        """Receiver and clock-key counters (ints written by their own threads; copies)."""
        inbox, cs = self._inbox, self._clock_sync
        return {
            "received": inbox.received if inbox else 0,
            "inbox_overflow": inbox.overflow if inbox else 0,
            "unpaired": inbox.unpaired if inbox else 0,
            "stale_epoch": inbox.stale_epoch if inbox else 0,
            "rejected_by_reason": {k: v for k, v in inbox.rejected.items() if v} if inbox else {},
            "clock_samples": cs.samples if cs else 0,
            "clock_received": cs.received if cs else 0,
            "clock_rejected": sum(cs.rejected.values()) if cs else 0,
            "clock_rejected_by_reason": {k: v for k, v in cs.rejected.items() if v} if cs else {},
            "throttled_s": (inbox.budget.throttled_s if inbox else 0.0) + (cs.budget.throttled_s if cs else 0.0),
            "operator_received": self._operator_inbox.received if self._operator_inbox else 0,
            "operator_overflow": self._operator_inbox.overflow if self._operator_inbox else 0,
        }

    def session_status(self) -> dict[str, Any]:
        """The handshake's state (adopted peer epoch, agreement mismatch) and counters."""
        return {} if self._clock_sync is None else self._clock_sync.status()

    # lifecycle --------------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything and close the transport (idempotent, after the tick ended)."""
        for part in (self._clock_sync, self._inbox, self._operator_inbox):
            if part is not None:
                part.close()
        self._clock_sync = self._inbox = self._operator_inbox = None
        self._status_pub = self._feedback_pub = None
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._watch = None
        self._publisher = None
        self.transport.close()
