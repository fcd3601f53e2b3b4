"""The Zenoh implementation of :class:`~teleop.shared.runtime.transport.interface.TransportLike`.

:class:`Transport` wraps a ``zenoh.Session`` (eclipse-zenoh 1.10): publishers that never block
(``CongestionControl.DROP``, ``Priority.REAL_TIME``, ``express=True``); ``subscribe`` fills a
``zenoh.handlers.RingChannel`` that its reader polls with ``try_recv``, ``subscriber`` a
``FifoChannel`` whose ``recv`` blocks a receiver thread with the GIL released (no Python callback
runs on arrival); liveliness tokens and watches.

Runtime threads: setting ``low_latency_runtime=True`` exports :data:`LOW_LATENCY_RUNTIME` as
``ZENOH_RUNTIME`` before this process opens its first session. Zenoh reads that variable once,
when its runtime starts, which is at the first ``zenoh.open`` (not at ``import zenoh``);
afterwards it has no effect (see :func:`apply_low_latency_runtime`). An explicitly exported
``ZENOH_RUNTIME`` is never overwritten. Measured effect: ``tools/bench_transport.py``.
"""

from __future__ import annotations

import json
import os
import threading
import warnings
from typing import Any

import zenoh
from teleop.shared.runtime.transport.interface import (
    PRIORITIES,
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


_LOG_LOCK = threading.Lock()
_LOG_INITIALISED = False
_RUNTIME_LOCK = threading.Lock()
_RUNTIME_STARTED = False  # set when this module opens the process's first zenoh session


def _init_log() -> None:
    """``zenoh.init_log_from_env_or("error")``, once per process (RUST_LOG overrides)."""
    global _LOG_INITIALISED
    with _LOG_LOCK:
        if not _LOG_INITIALISED:
            zenoh.init_log_from_env_or("error")
            _LOG_INITIALISED = True


def apply_low_latency_runtime() -> bool:
    """Export :data:`LOW_LATENCY_RUNTIME` as ``ZENOH_RUNTIME`` if it can still take effect.

    Returns True when the merged runtime will be (or already is) in use: the variable was
    exported before the first session of this process was opened through this module. Returns
    False (and warns) when a session was already opened with another runtime, or when the
    user exported a different ``ZENOH_RUNTIME`` (which is left untouched).
    """
    with _RUNTIME_LOCK:
        current = os.environ.get("ZENOH_RUNTIME")
        if current == LOW_LATENCY_RUNTIME:
            return True
        if current is not None:
            warnings.warn(
                "ZENOH_RUNTIME is already set by the environment; low_latency_runtime ignored",
                RuntimeWarning,
                stacklevel=2,
            )
            return False
        if _RUNTIME_STARTED:
            warnings.warn(
                "the zenoh runtime already started in this process; low_latency_runtime "
                "only takes effect before the first session is opened",
                RuntimeWarning,
                stacklevel=2,
            )
            return False
        os.environ["ZENOH_RUNTIME"] = LOW_LATENCY_RUNTIME
        return True


def _open_session(config: zenoh.Config) -> zenoh.Session:
    global _RUNTIME_STARTED
    _init_log()
    with _RUNTIME_LOCK:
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
        try:
            self._pub.undeclare()
        except Exception:  # zenoh.ZError, or "Already borrowed" from a put in another thread
            pass


class _ZenohInbox:
    __slots__ = ("key", "capacity", "_sub", "_closed")

    def __init__(self, key: str, capacity: int, sub: Any) -> None:
        self.key = key
        self.capacity = capacity
        self._sub = sub
        self._closed = False

    def drain(self) -> list[bytes]:
        """``try_recv`` until empty (~0.1 us when empty). DELETE samples are skipped."""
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
            try:
                self._sub.undeclare()
            except Exception:  # ZError, or "Already borrowed" from another thread
                pass


class _ZenohSubscriber:
    """A FIFO subscriber whose ``recv`` blocks (with the GIL released) until a sample comes."""

    __slots__ = ("key", "_sub", "_closed")

    def __init__(self, key: str, sub: Any) -> None:
        self.key = key
        self._sub = sub
        self._closed = False

    def recv(self) -> bytes:
        put = zenoh.SampleKind.PUT
        while True:
            try:
                sample = self._sub.recv()
            except Exception as exc:  # undeclared, or the session closed: nothing more will come
                raise TransportClosedError(f"recv on {self.key}: {exc}") from exc
            if sample.kind == put:
                return sample.payload.to_bytes()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._sub.undeclare()
            except Exception:  # a receiver blocked in recv() holds the handler ("Already borrowed"):
                pass  # closing the session ends that recv; the process leaves with os._exit


class _ZenohToken:
    __slots__ = ("key", "_token")

    def __init__(self, key: str, token: zenoh.LivelinessToken) -> None:
        self.key = key
        self._token = token

    def undeclare(self) -> None:
        try:
            self._token.undeclare()
        except Exception:  # zenoh.ZError, or "Already borrowed" while another thread uses it
            pass

    def close(self) -> None:
        self.undeclare()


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
        self._poll()
        return bool(self._alive)

    @property
    def alive_keys(self) -> frozenset[str]:
        self._poll()
        return frozenset(self._alive)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._alive.clear()
            try:
                self._sub.undeclare()
            except Exception:  # ZError, or "Already borrowed" from another thread
                pass


class Transport:
    """A Zenoh session for one daemon. Not thread-safe for declarations; ``put``/``drain`` are.

    Usage::

        t = Transport(default_for_side("local", session="run1"))
        t.open()
        pub = t.publisher(state_key("run1", "local"))
        inbox = t.subscribe(state_key("run1", "remote"))
        ...  # each tick: for b in inbox.drain(): ...; pub.put(encoded)
        t.close()
    """

    def __init__(self, config: TransportConfig | None = None) -> None:
        self.config = config if config is not None else TransportConfig()
        build_zenoh_config(self.config)  # validate early; rebuilt at each open()
        self._session: zenoh.Session | None = None
        self._owned: list[Any] = []
        self.low_latency_runtime_applied = False

    # lifecycle ------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the session (idempotent). In peer mode this succeeds even if nobody listens."""
        if self._session is not None:
            return
        if self.config.low_latency_runtime:
            self.low_latency_runtime_applied = apply_low_latency_runtime()
        self._session = _open_session(build_zenoh_config(self.config))

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        session, self._session = self._session, None
        for obj in reversed(self._owned):
            obj.close()
        self._owned.clear()
        if session is not None:
            try:
                session.close()
            except Exception:  # ZError, or "Already borrowed" from another thread
                pass

    def __enter__(self) -> Transport:
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None and not self._session.is_closed()

    @property
    def session(self) -> zenoh.Session:
        """The underlying ``zenoh.Session`` (for tools and benchmarks)."""
        if self._session is None:
            raise TransportClosedError("transport is not open")
        return self._session

    # data -----------------------------------------------------------------------------------
    def publisher(self, key: str, *, priority: str = "real_time", express: bool = True) -> _ZenohPublisher:
        """A non-blocking publisher: ``CongestionControl.DROP``, ``priority``, ``express``."""
        _check_priority(priority)
        pub = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=_PRIORITIES[priority],
            express=express,
        )
        wrapped = _ZenohPublisher(key, pub)
        self._owned.append(wrapped)
        return wrapped

    def subscribe(self, key: str, capacity: int = 256) -> _ZenohInbox:
        """Subscribe into a ``RingChannel(capacity)``: no Python code runs on arrival."""
        _check_capacity(capacity)
        sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        inbox = _ZenohInbox(key, capacity, sub)
        self._owned.append(inbox)
        return inbox

    def subscriber(self, key: str, capacity: int = 256) -> _ZenohSubscriber:
        """Subscribe into a ``FifoChannel(capacity)`` read by a blocking ``recv`` (a receiver thread)."""
        _check_capacity(capacity)
        sub = _ZenohSubscriber(key, self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity)))
        self._owned.append(sub)
        return sub

    # liveliness -----------------------------------------------------------------------------
    def declare_token(self, key: str) -> _ZenohToken:
        """Declare a liveliness token; it vanishes when undeclared or when the session dies."""
        token = _ZenohToken(key, self.session.liveliness().declare_token(key))
        self._owned.append(token)
        return token

    def watch_liveliness(self, key: str, *, capacity: int = 256) -> _ZenohLivelinessWatch:
        """Watch tokens matching ``key`` (existing ones included: ``history=True``)."""
        _check_capacity(capacity)
        sub = self.session.liveliness().declare_subscriber(key, zenoh.handlers.RingChannel(capacity), history=True)
        watch = _ZenohLivelinessWatch(key, sub)
        self._owned.append(watch)
        return watch

    # introspection --------------------------------------------------------------------------
    @property
    def zid(self) -> str:
        return str(self.session.zid())

    def peers(self) -> list[str]:
        """Zenoh ids of the peers directly connected (``info.peers_zid()``); not identities."""
        if self._session is None:
            return []
        return [str(z) for z in self._session.info.peers_zid()]

    def routers(self) -> list[str]:
        """Zenoh ids of the routers this session is connected to (``info.routers_zid()``)."""
        if self._session is None:
            return []
        return [str(z) for z in self._session.info.routers_zid()]


def configured_endpoints(config: zenoh.Config, which: str, mode: str) -> list[str]:
    """The ``which`` ("listen" | "connect") endpoints of a zenoh config for ``mode``.

    Zenoh accepts a plain list or a per-mode table (``{router: [...], peer: [...]}``).
    """
    raw = json.loads(config.get_json(f"{which}/endpoints"))
    if isinstance(raw, dict):
        raw = raw.get(mode) or []
    return [str(e) for e in (raw or [])]
