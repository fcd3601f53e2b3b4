"""The network side of one station daemon, behind one object: :class:`StationTransport`.

Over any transport (Zenoh, or the tests' in-memory hub), every message tagged and checked under the
pair's :class:`~teleop.shared.protocol.wire.Authenticator`: the peer's states (screened before
anything is built, under the per-run key, only of the epoch the handshake adopted, stamped on arrival:
:class:`StampedInbox`),
this station's states, the handshake and clock exchange (:class:`SessionLink`), liveliness, the
status record, and on a local station driven from outside the operator's set-points (:class:`RawInbox`)
and feedback. See docs/SECURITY.md.

The receive path and its sizing argument (why a flood cannot starve it) are in
:mod:`teleop.shared.runtime.receivers`.

Threads and who owns what: the **tick thread** (caller of ``drain``, ``publish``, ``peer_alive``,
``drain_operator``) owns the state publisher, the liveliness watch and the "seen the peer's token"
flag; **Zenoh's RX threads** (or the publisher's, on the memory hub) only push into the raw rings;
each **receiver thread** (``rx:<key>``, ``clock-rx``) owns its budget and its counters (ints only it
writes) and hands ``(t_arrival, item)`` to a bounded deque the tick drains; the **clock threads**
(``clock-tx``, ``clock-rx``) own the clock publisher, and use the handshake, clock exchange and
offset estimator under one lock (the handshake publishes an immutable
:class:`~teleop.shared.protocol.handshake.SessionView` the state receiver reads); the **supervisor**
owns the status and feedback publishers and runs ``open`` / ``close`` before and after the tick.

Station time is ``time.perf_counter() + base()`` (``base``: one float; how the receivers snapshot it:
:mod:`teleop.shared.runtime.receivers`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from teleop.shared.core.operator_input import SetpointGate
from teleop.shared.protocol.wire import (
    Agreement,
    Authenticator,
    StateMsg,
    seal,
)
from teleop.shared.runtime.receivers import (
    CLOCK_RING,
    OPERATOR_RING,
    STATE_RING,
    OperatorInbox,
    RawInbox,
    SessionLink,
    StampedInbox,
)
from teleop.shared.runtime.transport.interface import (
    Publisher,
    Subscriber,
    TransportLike,
    clock_key,
    liveliness_key,
    operator_key,
    state_key,
    status_key,
)
from teleop.shared.side import Side


class StartupError(RuntimeError):
    """The daemon could not start (a port in use, a certificate that does not load, ...): one line,
    the cause and the fix."""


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
    """The peer link of one station daemon over an unopened transport (:meth:`open` opens it,
    :meth:`close` closes it): station time is ``time.perf_counter() + base()`` (s; ``base`` one
    float, read once per use), ``clock_sync_hz`` the ping and HELLO rate (Hz), ``agreement`` what
    this station runs (the handshake refuses a peer that differs); ``operator``: also take the
    external operator's set-points through this gate and send its feedback (``operator_feed``: from that
    subscription instead of the pair's set-point key, and no feedback: ``--operator ros2``). The status record and
    the feedback are sealed under the status key (pair key -> operator key -> status key,
    :func:`~teleop.shared.protocol.wire.derive_key`)."""

    def __init__(self, transport: TransportLike, *, session: str, side: str, base: Callable[[], float],
                 epoch: int, clock_sync_hz: float, inbox_capacity: int, auth: Authenticator,
                 agreement: Agreement, operator: SetpointGate | None = None, operator_feed: Subscriber | None = None,
                 receive: str = "tick") -> None:  # fmt: skip
        self.transport = transport
        self.receive = receive  # "tick": the tick screens the peer's states itself; "thread": a receiver thread does
        self.session = session
        self.side = side
        self.peer = Side(side).peer
        self.base = base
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
        self.status_auth = auth.derived("operator").derived("status")
        self._status_pub: Publisher | None = None
        self._operator_inbox: OperatorInbox | None = None
        self._feedback_pub: Publisher | None = None
        self.operator_feed = operator_feed  # set-points from elsewhere (ROS 2): no feedback on the pair's session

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
                t.publisher(clock_key(name, self.side)), t.subscriber(clock_key(name, self.peer), CLOCK_RING),
                self.side, self.base, epoch=self.epoch, rate_hz=self.clock_sync_hz, auth=self.auth,
                agreement=self.agreement,
            )  # fmt: skip
            self._inbox = StampedInbox(t.subscriber(state_key(name, self.peer), STATE_RING),
                                       self.base, self.inbox_capacity,
                                       peer_code=Side(self.peer).code, session=self._clock_sync.session,
                                       dof=self.agreement.dof, polled=self.receive == "tick")  # fmt: skip
            self._token = t.declare_token(liveliness_key(name, self.side))
            self._watch = t.watch_liveliness(liveliness_key(name, self.peer))
            self._status_pub = t.publisher(status_key(name, self.side), priority="data_low", express=False)
            if self.operator is not None and self.operator_feed is not None:
                self._operator_inbox = OperatorInbox(self.operator_feed, self.base, 64, gate=self.operator)
            elif self.operator is not None:
                self._operator_inbox = OperatorInbox(t.subscriber(operator_key(name, "setpoint"), OPERATOR_RING),
                                                     self.base, 64, gate=self.operator)  # fmt: skip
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

    def run_auth(self) -> Authenticator | None:
        """This run's key for the states this station sends (None before the handshake: nothing to send)."""
        return None if self._clock_sync is None else self._clock_sync.session().run_auth

    def publish(self, payload: bytes) -> None:
        """Send one of this station's state messages (never blocks; dropped under congestion)."""
        assert self._publisher is not None, "open() first"
        self._publisher.put(payload)

    def peer_alive(self) -> bool:
        """False once the peer's liveliness token was seen and then vanished (before that the
        watchdog decides alone: a network that hides tokens must not keep the stations apart)."""
        alive = bool(self._watch is not None and self._watch.alive)
        self._peer_seen = self._peer_seen or alive
        return alive or not self._peer_seen

    def drain_operator(self) -> list[tuple[float, Any]]:
        """The operator's ready joint set-points since the last call (rad), with arrival times (s)."""
        return [] if self._operator_inbox is None else self._operator_inbox.drain()

    # supervisor ---------------------------------------------------------------------------------
    def publish_status(self, payload: bytes) -> None:
        """Publish this station's status record (never blocks; dropped under congestion)."""
        if self._status_pub is not None:
            self._status_pub.put(seal(payload, self.status_auth, status_key(self.session, self.side)))

    def publish_feedback(self, payload: bytes) -> None:
        """Send the operator its feedback (felt torque, mode); no-op without ``operator``."""
        if self._feedback_pub is not None:
            self._feedback_pub.put(seal(payload, self.status_auth, operator_key(self.session, "feedback")))

    def via(self) -> dict[str, list[str]]:
        """What this station's session goes through: the Zenoh ids of the routers it is connected to now
        (``routers``, empty when peer-to-peer or cut off) and the endpoints it connects to (``connect``)."""
        routers = getattr(self.transport, "routers", None)
        config = getattr(self.transport, "config", None)
        try:
            zids = [str(z) for z in routers()] if callable(routers) else []
        except Exception:  # a closing session: nothing to name
            zids = []
        return {"routers": zids, "connect": [str(e) for e in getattr(config, "connect", ()) or ()]}

    def receiver_thread_ids(self) -> list[int]:
        """Kernel thread ids of the state receiver thread (for its scheduling policy)."""
        tid = None if self._inbox is None else self._inbox.native_id
        return [] if tid is None else [tid]

    # any thread -------------------------------------------------------------------------------
    def _receivers(self) -> list[RawInbox]:
        return [r for r in (self._inbox, self._clock_sync, self._operator_inbox) if r is not None]

    @property
    def lost(self) -> bool:
        """The transport ended under the station (a receive thread's subscription closed)."""
        return any(r.lost for r in self._receivers())

    @property
    def failure(self) -> str | None:
        """One line for the first receiver that stopped on an exception, else None (any thread)."""
        return next((r.failure for r in self._receivers() if r.failure is not None), None)

    def clock_estimate(self) -> tuple[float, float] | None:
        """(peer clock minus own clock, uncertainty) in seconds, or None before any exchange."""
        return None if self._clock_sync is None else self._clock_sync.estimate()

    def counters(self) -> dict[str, Any]:
        """Receiver and clock-key counters (ints written by their own threads; copies)."""
        inbox, cs, op = self._inbox, self._clock_sync, self._operator_inbox
        rx: dict[str, Any] = {}
        for what, r in (("state", inbox), ("clock", cs), ("operator", op)):
            if r is not None:
                rx[what] = r.ring_counts | {"errors": r.errors}
        if inbox is not None:
            rx["state"] |= {"authenticated": inbox.authenticated, "queued_overflow": inbox.overflow}
        return {
            "inbox_overflow": inbox.overflow if inbox else 0,
            "unpaired": inbox.unpaired if inbox else 0,
            "stale_epoch": inbox.stale_epoch if inbox else 0,
            "rejected_by_reason": {k: v for k, v in inbox.rejected.items() if v} if inbox else {},
            "clock_samples": cs.samples if cs else 0,
            "clock_origin_moved": cs.origin_moved if cs else 0,
            "clock_rejected_by_reason": {k: v for k, v in cs.rejected.items() if v} if cs else {},
            "receivers": rx,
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
