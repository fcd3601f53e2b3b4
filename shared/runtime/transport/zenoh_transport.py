"""The Zenoh :class:`~teleop.shared.runtime.transport.interface.TransportLike`: :class:`Transport`.

It wraps a ``zenoh.Session`` (eclipse-zenoh 1.10): publishers that never block
(``CongestionControl.DROP``, ``Priority.REAL_TIME``, ``express=True``); subscriptions into a
``RingChannel`` polled with ``try_recv`` (``subscribe``), or (``subscriber``, the daemons' receive
path) a callback run directly on Zenoh's RX thread (``Callback(..., indirect=False)``) that stamps
the arrival and pushes into an :class:`~teleop.shared.runtime.transport.interface.ArrivalRing`
(bounded, drop-oldest) and returns: no Zenoh thread ever waits for a consumer (a ``FifoChannel``
would block it when full, and with it every other key of that link); liveliness tokens and watches.

``low_latency_runtime=True`` exports :data:`LOW_LATENCY_RUNTIME` as ``ZENOH_RUNTIME``, which Zenoh
reads once, at the process's first ``zenoh.open``; an exported ``ZENOH_RUNTIME`` is never
overwritten. Measured effect: ``tools/bench/transport.py``.

Closing a handle swallows any error (zenoh's ``ZError``, or "Already borrowed" while another thread
uses it).
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import warnings
from typing import Any

import zenoh
from teleop.shared.runtime.transport.interface import (
    PRIORITIES,
    ArrivalRing,
    TransportBase,
    TransportClosedError,
    _check_capacity,
    _check_priority,
)
from teleop.shared.runtime.transport.settings import TransportConfig, build_zenoh_config

#: All of a session's runtime pools handed over to one ``app`` worker thread (docs/FACTS.md:
#: loopback RTT p50 ~300 -> ~250 us, p99 ~3-4 ms -> ~0.8 ms on a 2-vCPU VM).
LOW_LATENCY_RUNTIME = (
    "(rx:(handover:app),tx:(handover:app),acc:(handover:app),net:(handover:app),app:(worker_threads:1))"
)

_PRIORITIES: dict[str, zenoh.Priority] = {name: getattr(zenoh.Priority, name.upper()) for name in PRIORITIES}


_RUNTIME_LOCK = threading.Lock()
_LOG_INITIALISED = False
_RUNTIME_STARTED = False  # set when this module opens the process's first zenoh session


def apply_low_latency_runtime() -> None:
    """Export :data:`LOW_LATENCY_RUNTIME` as ``ZENOH_RUNTIME`` if it can still take effect (else warn)."""
    with _RUNTIME_LOCK:
        current = os.environ.get("ZENOH_RUNTIME")
        if current is None and not _RUNTIME_STARTED:
            os.environ["ZENOH_RUNTIME"] = LOW_LATENCY_RUNTIME
        elif current != LOW_LATENCY_RUNTIME:
            why = (
                "ZENOH_RUNTIME is already set by the environment; low_latency_runtime ignored"
                if current is not None
                else "the zenoh runtime already started in this process; low_latency_runtime "
                "only takes effect before the first session is opened"
            )
            warnings.warn(why, RuntimeWarning, stacklevel=2)


def _open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open``; the process's first call starts zenoh's log at "error" (RUST_LOG overrides)."""
    global _LOG_INITIALISED, _RUNTIME_STARTED
    with _RUNTIME_LOCK:
        if not _LOG_INITIALISED:
            zenoh.init_log_from_env_or("error")
            _LOG_INITIALISED = True
        session = zenoh.open(config)
        _RUNTIME_STARTED = True
    return session


class _ZenohPublisher:
    __slots__ = ("key", "_pub")

    def __init__(self, key: str, pub: zenoh.Publisher) -> None:
        self.key = key
        self._pub = pub

    def put(self, payload: bytes) -> None:
        """Hand ``payload`` to Zenoh (~8-16 us, GIL released); dropped if the queue is full."""
        try:
            self._pub.put(payload)
        except zenoh.ZError as exc:
            raise TransportClosedError(f"put on {self.key}: {exc}") from exc

    @property
    def matching(self) -> bool:
        """True when at least one subscriber matches this publisher's key."""
        try:
            status: Any = self._pub.matching_status  # a MatchingStatus at runtime (stub: bool)
            return bool(getattr(status, "matching", status))
        except zenoh.ZError:
            return False

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._pub.undeclare()


class _ZenohQueue:
    """A subscription into a Zenoh ``RingChannel``: ``drain`` polls it with ``try_recv`` (~0.1 us
    when empty). DELETE samples are skipped."""

    __slots__ = ("key", "capacity", "_sub", "_closed")

    def __init__(self, key: str, capacity: int, sub: Any) -> None:
        self.key = key
        self.capacity = capacity
        self._sub = sub
        self._closed = False

    def drain(self) -> list[bytes]:
        out: list[bytes] = []
        if self._closed:
            return out
        try_recv = self._sub.try_recv
        put = zenoh.SampleKind.PUT
        try:
            while (sample := try_recv()) is not None:
                if sample.kind == put:
                    out.append(sample.payload.to_bytes())
        except zenoh.ZError:  # the session was closed under us: nothing more will arrive
            self._closed = True
        return out

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(Exception):
                self._sub.undeclare()


class _ZenohSubscriber:
    """A subscription whose callback runs on Zenoh's RX thread: PUT samples are stamped and pushed
    into ``ring`` (an :class:`ArrivalRing`: an append under a short lock, ~1-2 us with the GIL),
    DELETEs skipped; nothing raised there reaches Zenoh. ``closed`` once undeclared or the session
    closed (Zenoh calls ``drop`` then). Threads: the callback is Zenoh's, the rest the declarer's."""

    __slots__ = ("key", "ring", "_sub", "_closed")

    def __init__(self, key: str, capacity: int, session: zenoh.Session) -> None:
        self.key = key
        self.ring = ArrivalRing(key, capacity)
        self._closed = False
        push, put = self.ring.push, zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == put:
                push(sample.payload.to_bytes())

        handler = zenoh.handlers.Callback(on_sample, self._dropped, indirect=False)
        self._sub = session.declare_subscriber(key, handler)

    def _dropped(self) -> None:  # Zenoh's: the subscriber was undeclared or the session closed
        self._closed = True
        self.ring.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(Exception):
                self._sub.undeclare()
            self.ring.close()


class _ZenohToken:
    __slots__ = ("key", "_token")

    def __init__(self, key: str, token: zenoh.LivelinessToken) -> None:
        self.key = key
        self._token = token

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):
            self._token.undeclare()

    close = undeclare


class _ZenohLivelinessWatch:
    """Liveliness subscriber with ``history=True`` on a RingChannel, folded on each poll."""

    def __init__(self, key: str, sub: Any) -> None:
        self.key = key
        self._sub = sub
        self._alive: set[str] = set()
        self._closed = False
        self._lock = threading.Lock()

    def _poll(self) -> None:
        if self._closed:
            return
        with self._lock:
            try:
                while (sample := self._sub.try_recv()) is not None:
                    k = str(sample.key_expr)
                    if sample.kind == zenoh.SampleKind.PUT:
                        self._alive.add(k)
                    else:
                        self._alive.discard(k)
            except zenoh.ZError:
                self._closed = True
                self._alive.clear()

    @property
    def alive(self) -> bool:
        return bool(self.alive_keys)

    @property
    def alive_keys(self) -> frozenset[str]:
        self._poll()
        return frozenset(self._alive)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._alive.clear()
            with contextlib.suppress(Exception):
                self._sub.undeclare()


class Transport(TransportBase):
    """A Zenoh session for one daemon. Not thread-safe for declarations; ``put``/``drain`` are."""

    def __init__(self, config: TransportConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else TransportConfig()
        build_zenoh_config(self.config)  # validate early; rebuilt at each open()
        self._session: zenoh.Session | None = None

    def open(self) -> None:
        """Open the session (idempotent). In peer mode this succeeds even if nobody listens."""
        if self._session is not None:
            return
        if self.config.low_latency_runtime:
            apply_low_latency_runtime()
        self._session = _open_session(build_zenoh_config(self.config))

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        session, self._session = self._session, None
        self._close_owned()
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None and not self._session.is_closed()

    @property
    def session(self) -> zenoh.Session:
        """The underlying ``zenoh.Session`` (for tools and benchmarks)."""
        if self._session is None:
            raise TransportClosedError("transport is not open")
        return self._session

    def publisher(self, key: str, *, priority: str = "real_time", express: bool = True) -> _ZenohPublisher:
        """A non-blocking publisher: ``CongestionControl.DROP``, ``priority``, ``express``."""
        _check_priority(priority)
        drop = zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(
            key, congestion_control=drop, priority=_PRIORITIES[priority], express=express
        )
        return self._own(_ZenohPublisher(key, pub))

    def subscribe(self, key: str, capacity: int = 256) -> _ZenohQueue:
        """Subscribe into a ``RingChannel(capacity)``, polled by ``drain``."""
        return self._queue(key, capacity, zenoh.handlers.RingChannel)

    def subscriber(self, key: str, capacity: int = 256) -> _ZenohSubscriber:
        """Subscribe with a callback on Zenoh's RX thread into an ``ArrivalRing(capacity)`` (a
        receiver thread of the caller's waits on it)."""
        _check_capacity(capacity)
        return self._own(_ZenohSubscriber(key, capacity, self.session))

    def _queue(self, key: str, capacity: int, handler: Any) -> _ZenohQueue:
        _check_capacity(capacity)
        return self._own(_ZenohQueue(key, capacity, self.session.declare_subscriber(key, handler(capacity))))

    def declare_token(self, key: str) -> _ZenohToken:
        """Declare a liveliness token; it vanishes when undeclared or when the session dies."""
        return self._own(_ZenohToken(key, self.session.liveliness().declare_token(key)))

    def watch_liveliness(self, key: str, *, capacity: int = 256) -> _ZenohLivelinessWatch:
        """Watch tokens matching ``key`` (existing ones included: ``history=True``)."""
        _check_capacity(capacity)
        sub = self.session.liveliness().declare_subscriber(key, zenoh.handlers.RingChannel(capacity), history=True)
        return self._own(_ZenohLivelinessWatch(key, sub))

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    def peers(self) -> list[str]:
        """Zenoh ids of the peers directly connected (``info.peers_zid()``); not identities."""
        return [str(z) for z in self._session.info.peers_zid()] if self._session is not None else []

    def routers(self) -> list[str]:
        """Zenoh ids of the routers this session is connected to (``info.routers_zid()``)."""
        return [str(z) for z in self._session.info.routers_zid()] if self._session is not None else []


def configured_endpoints(config: zenoh.Config, which: str, mode: str) -> list[str]:
    """The ``which`` ("listen" | "connect") endpoints of a zenoh config for ``mode`` (a plain list,
    or a per-mode table ``{router: [...], peer: [...]}``)."""
    raw = json.loads(config.get_json(f"{which}/endpoints"))
    if isinstance(raw, dict):
        raw = raw.get(mode) or []
    return [str(e) for e in (raw or [])]
