"""The network side of one station daemon, behind one object: :class:`StationTransport`.

It carries everything a station daemon exchanges with its peer, over any
:class:`shared.transport.TransportLike` (Zenoh, or the in-memory hub of the tests):

* the peer's states, stamped on arrival by a receiver thread (:class:`StampedInbox`);
* this station's own states (:meth:`StationTransport.publish`);
* the NTP-style clock exchange on its own key, outside the delay emulation (:class:`ClockSync`);
* liveliness: this station's token, and whether the peer's token vanished;
* this station's status record (:meth:`StationTransport.publish_status`, once a second) and,
  on a local station driven from outside, the operator's set-points (a second stamped inbox,
  :meth:`~StationTransport.drain_operator`) and the feedback sent back to the operator.

Threads and who owns what:

* the **caller of** :meth:`StationTransport.drain`, :meth:`~StationTransport.publish` and
  :meth:`~StationTransport.peer_alive` (the daemon's tick thread) owns the publisher, the
  liveliness watch and the "seen the peer's token" flag;
* the **receiver thread** (``rx:...``) owns the subscriber; it hands ``(t_arrival, bytes)``
  to a bounded deque (appends and pops are atomic), and its two counters are ints only it
  writes;
* the **clock threads** (``clock-tx``, ``clock-rx``) own the clock publisher, subscriber and
  the offset estimator; :meth:`~StationTransport.clock_estimate` reads the estimator under
  its lock;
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
from collections.abc import Callable
from typing import Any

from shared.clock import ClockSample, OffsetEstimator
from shared.config import ConfigError
from shared.transport import (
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
from shared.wire import PING, PONG, ClockMsg, DecodeError, decode, encode_clock

SIDE_CODES = {"local": 0, "remote": 1}


class StartupError(RuntimeError):
    """The daemon could not start (a port in use, a certificate that does not load, ...).

    ``str(exc)`` is one line naming the cause and the fix.
    """


class StampedInbox:
    """A receiver thread blocking on a subscriber; the tick drains ``(t_arrival, bytes)``.

    The deque is bounded (``capacity``): when the tick falls behind, the oldest samples go,
    and are counted in ``overflow``.
    """

    def __init__(self, subscriber: Subscriber, clock: Callable[[], float], capacity: int) -> None:
        self._queue: collections.deque[tuple[float, bytes]] = collections.deque(maxlen=capacity)
        self._sub = subscriber
        self._clock = clock
        self.received = 0
        self.overflow = 0
        self.closing = False  # set by close(): an end of the subscription after it is not a loss
        self.lost = False  # the subscription ended while nobody was closing it
        self._thread = threading.Thread(target=self._run, name=f"rx:{subscriber.key}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        recv, clock, queue = self._sub.recv, self._clock, self._queue
        cap = queue.maxlen or 0
        while True:
            try:
                payload = recv()
            except TransportClosedError:
                self.lost = not self.closing
                return
            t = clock()
            if len(queue) >= cap:
                self.overflow += 1
            queue.append((t, payload))
            self.received += 1

    @property
    def native_id(self) -> int | None:
        """The receiver thread's kernel thread id (for its scheduling policy)."""
        return self._thread.native_id

    def drain(self) -> list[tuple[float, bytes]]:
        """Everything that arrived since the last drain, oldest first (tick thread)."""
        queue = self._queue
        out = []
        while queue:
            out.append(queue.popleft())
        return out

    def close(self) -> None:
        self.closing = True
        self._sub.close()
        self._thread.join(timeout=1.0)


class ClockSync:
    """Both sides ping each other and answer the other's pings (symmetric NTP exchange).

    ``estimator`` holds offset samples ``peer_clock - own_clock`` (s), guarded by a lock: the
    receive thread adds to it, any thread may call :meth:`estimate`.
    """

    def __init__(self, publisher: Publisher, subscriber: Subscriber, side: str, clock: Callable[[], float],
                 *, epoch: int, rate_hz: float) -> None:  # fmt: skip
        self.side_code = SIDE_CODES[side]
        self.epoch = epoch
        self.clock = clock
        self.period = 1.0 / rate_hz
        self.estimator = OffsetEstimator(window=64, keep=8)
        self._estimator_lock = threading.Lock()
        self.samples = 0
        self.rejected = 0
        self.lost = False  # the exchange's subscription ended while nobody was closing it
        self._pub = publisher
        self._sub = subscriber
        self._seq = 0
        self._stop = threading.Event()
        self._rx = threading.Thread(target=self._receive, name="clock-rx", daemon=True)
        self._tx = threading.Thread(target=self._ping, name="clock-tx", daemon=True)
        self._rx.start()
        self._tx.start()

    def _ping(self) -> None:
        while not self._stop.wait(self.period):
            t0 = self.clock()
            if t0 < 0.0:  # station time starts at the agreed origin; the wire refuses t < 0
                continue
            self._seq += 1
            msg = ClockMsg(PING, self.side_code, self.epoch, self._seq, t0, 0.0, 0.0)
            try:
                self._pub.put(encode_clock(msg))
            except TransportClosedError:
                return

    def _receive(self) -> None:
        recv = self._sub.recv
        while not self._stop.is_set():
            try:
                payload = recv()
            except TransportClosedError:
                self.lost = not self._stop.is_set()
                return
            t_arrival = self.clock()
            try:
                msg = decode(payload)
            except DecodeError:
                self.rejected += 1
                continue
            if not isinstance(msg, ClockMsg) or msg.side == self.side_code:
                self.rejected += 1
                continue
            if msg.kind == PING and t_arrival >= 0.0:
                pong = ClockMsg(PONG, self.side_code, self.epoch, msg.seq, msg.t0, t_arrival, self.clock())
                try:
                    self._pub.put(encode_clock(pong))
                except TransportClosedError:
                    return
            elif msg.kind == PONG and msg.epoch != self.epoch:
                with self._estimator_lock:
                    self.estimator.add(ClockSample(msg.t0, msg.t1, msg.t2, t_arrival))
                self.samples += 1

    def estimate(self) -> tuple[float, float] | None:
        """(offset peer - own, uncertainty) in seconds, or None before any sample."""
        with self._estimator_lock:  # iterating the deque while the receiver appends raises RuntimeError
            return self.estimator.estimate()

    def close(self) -> None:
        self._stop.set()
        self._sub.close()
        self._pub.close()
        self._rx.join(timeout=1.0)
        self._tx.join(timeout=1.0)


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
        transport: a closed :class:`~shared.transport.TransportLike`; :meth:`open` opens it
            and :meth:`close` closes it.
        session: the experiment's session name (the second chunk of every key).
        side: ``"local"`` or ``"remote"``: this station.
        clock: station time (s), used for arrival stamps and clock messages.
        epoch: this process's epoch (clock messages carry it).
        clock_sync_hz: ping rate of the clock exchange (Hz).
        inbox_capacity: bounded receive queue (messages).
        operator: also subscribe to the external operator's set-points (a local station
            with ``--operator zenoh``) and declare the feedback publisher.
    """

    def __init__(self, transport: TransportLike, *, session: str, side: str, clock: Callable[[], float],
                 epoch: int, clock_sync_hz: float, inbox_capacity: int, operator: bool = False) -> None:  # fmt: skip
        if side not in SIDE_CODES:
            raise ConfigError("side", f"must be local or remote, got {side!r}")
        self.transport = transport
        self.session = session
        self.side = side
        self.peer = "remote" if side == "local" else "local"
        self.clock = clock
        self.epoch = epoch
        self.clock_sync_hz = clock_sync_hz
        self.inbox_capacity = inbox_capacity
        self._publisher: Publisher | None = None
        self._inbox: StampedInbox | None = None
        self._clock_sync: ClockSync | None = None
        self._token: Any = None
        self._watch: Any = None
        self._peer_seen = False
        self.operator = operator
        self._status_pub: Publisher | None = None
        self._operator_inbox: StampedInbox | None = None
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
            self._inbox = StampedInbox(t.subscriber(state_key(name, self.peer), 4 * self.inbox_capacity),
                                       self.clock, self.inbox_capacity)  # fmt: skip
            self._token = t.declare_token(liveliness_key(name, self.side))
            self._watch = t.watch_liveliness(liveliness_key(name, self.peer))
            self._clock_sync = ClockSync(
                t.publisher(clock_key(name, self.side)), t.subscriber(clock_key(name, self.peer)),
                self.side, self.clock, epoch=self.epoch, rate_hz=self.clock_sync_hz,
            )  # fmt: skip
            self._status_pub = t.publisher(status_key(name, self.side), priority="data_low", express=False)
            if self.operator:
                self._operator_inbox = StampedInbox(t.subscriber(operator_key(name, "setpoint"), 256), self.clock, 64)
                self._feedback_pub = t.publisher(operator_key(name, "feedback"), priority="interactive_low")
        except Exception as exc:
            self.close()
            raise StartupError(f"cannot declare the station's keys: {exc}") from exc
        return self

    # tick thread ------------------------------------------------------------------------------
    def drain(self) -> list[tuple[float, bytes]]:
        """The peer's payloads that arrived since the last call, with arrival times (s)."""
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
        return bool((self._inbox is not None and self._inbox.lost) or (self._clock_sync is not None and self._clock_sync.lost))

    def clock_estimate(self) -> tuple[float, float] | None:
        """(peer clock minus own clock, uncertainty) in seconds, or None before any exchange."""
        return None if self._clock_sync is None else self._clock_sync.estimate()

    def counters(self) -> dict[str, int]:
        """Receiver and clock-exchange counters (ints written by their own threads)."""
        inbox, cs = self._inbox, self._clock_sync
        return {
            "received": inbox.received if inbox else 0,
            "inbox_overflow": inbox.overflow if inbox else 0,
            "clock_samples": cs.samples if cs else 0,
            "clock_rejected": cs.rejected if cs else 0,
            "operator_received": self._operator_inbox.received if self._operator_inbox else 0,
            "operator_overflow": self._operator_inbox.overflow if self._operator_inbox else 0,
        }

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
