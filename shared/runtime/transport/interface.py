"""The one interface the daemons use, :class:`TransportLike`, the handles it hands out, and the
key expressions (one session name per experiment)::

    teleop/{session}/{side}/state    joint state, published by ``side`` (1 kHz)
    teleop/{session}/{side}/clock    handshake and clock ping-pong messages sent by ``side``
    teleop/{session}/{side}/alive    liveliness token of ``side``'s daemon
    teleop/{session}/{side}/status   ``side``'s status record, once a second (JSON, shared/runtime/status.py)
    teleop/{session}/operator/setpoint   an external operator's set-points (JSON, shared/core/operator_input.py)
    teleop/{session}/operator/feedback   what the local station sends back to it (felt torque, mode)

``put`` never blocks (a message is dropped under congestion); an :class:`Inbox` is polled
(``drain``); a :class:`Subscriber` hands each sample, stamped on arrival, to an
:class:`ArrivalRing` that a receiver thread of its own waits on and empties; liveliness is polled.
Nothing a transport delivers ever waits for a consumer: every queue is bounded and drops its
oldest entries, counted.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Protocol, Self, TypeVar, runtime_checkable

from teleop.shared.config import ConfigError
from teleop.shared.side import SIDES

#: Publisher priorities (Zenoh's, by name); the Zenoh implementation maps them.
PRIORITIES = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background")


class TransportClosedError(RuntimeError):
    """A put or declaration was attempted on a transport that is not open."""


_FORBIDDEN_CHUNK_CHARS = frozenset("/*$?#")


def validate_session(session: str, *, field_name: str = "transport.session") -> str:
    """``session`` if it is one usable key chunk (not empty, no surrounding whitespace, none of
    ``/ * $ ? #``), else :class:`ConfigError`."""
    if not isinstance(session, str) or not session:
        raise ConfigError(field_name, "session name must be a non-empty string")
    bad = sorted(set(session) & _FORBIDDEN_CHUNK_CHARS)
    if bad:
        raise ConfigError(field_name, f"session name {session!r} must not contain {' '.join(bad)}")
    if session != session.strip():
        raise ConfigError(field_name, f"session name {session!r} has surrounding whitespace")
    return session


def _check_side(side: str) -> str:
    if side not in SIDES:
        raise ConfigError("side", f"must be one of {', '.join(SIDES)}, got {side!r}")
    return side


def _side_key(session: str, side: str, leaf: str) -> str:
    return f"teleop/{validate_session(session)}/{_check_side(side)}/{leaf}"


def state_key(session: str, side: str) -> str:
    return _side_key(session, side, "state")


def clock_key(session: str, side: str) -> str:
    return _side_key(session, side, "clock")


def liveliness_key(session: str, side: str) -> str:
    return _side_key(session, side, "alive")


def status_key(session: str, side: str) -> str:
    return _side_key(session, side, "status")


OPERATOR_CHANNELS = ("setpoint", "feedback")


def operator_key(session: str, channel: str = "setpoint") -> str:
    if channel not in OPERATOR_CHANNELS:
        raise ConfigError("operator", f"channel must be one of {', '.join(OPERATOR_CHANNELS)}, got {channel!r}")
    return f"teleop/{validate_session(session)}/operator/{channel}"


@runtime_checkable
class Publisher(Protocol):
    """Sends bytes on one key. ``put`` never blocks (messages are dropped under congestion)."""

    key: str

    def put(self, payload: bytes) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Inbox(Protocol):
    """Bounded buffer of received payloads (the oldest dropped when full); ``drain``: all of them
    since the last drain, oldest first (empty after close)."""

    key: str
    capacity: int

    def drain(self) -> list[bytes]: ...

    def close(self) -> None: ...


class ArrivalRing:
    """The hand-over from a transport's delivering thread (Zenoh's RX thread, or the publisher's
    thread on the in-memory hub) to one consumer thread: bounded, drop-oldest, never blocking.

    ``push`` stamps the arrival (``time.perf_counter()``, s: the stations' clock before their
    origin is subtracted), appends ``(t_arrival, payload)`` and returns at once; beyond
    ``capacity`` the oldest entry goes, counted in ``dropped``. ``arrived`` counts every push.
    The consumer waits (``wait``, GIL released) and takes everything at once (``take``).

    Threads: ``push`` runs on the delivering thread(s) (Zenoh may deliver one key on two RX
    threads: a lock, held for an append, serialises them), ``wait`` / ``take`` on the consumer; the
    lock guards the deque and both counters, nothing else is shared.
    """

    __slots__ = ("key", "capacity", "arrived", "dropped", "closed", "_buf", "_lock", "_ready")

    def __init__(self, key: str, capacity: int) -> None:
        _check_capacity(capacity)
        self.key = key
        self.capacity = capacity
        self.arrived = 0
        self.dropped = 0
        self.closed = False
        self._buf: deque[tuple[float, bytes]] = deque()
        self._lock = threading.Lock()
        self._ready = threading.Event()

    def push(self, payload: bytes, t_arrival: float | None = None) -> None:
        """Stamp and append one payload (delivering thread; ~1 us, never waits for the consumer)."""
        with self._lock:  # stamped inside: the ring stays in arrival order across delivering threads
            t = time.perf_counter() if t_arrival is None else t_arrival
            buf = self._buf
            if len(buf) >= self.capacity:
                buf.popleft()
                self.dropped += 1
            buf.append((t, payload))
            self.arrived += 1
        if not self._ready.is_set():
            self._ready.set()

    def wait(self, timeout: float) -> bool:
        """Block (GIL released) until something arrived, the ring closed, or ``timeout`` (s) passed."""
        return self._ready.wait(timeout)

    def take(self) -> list[tuple[float, bytes]]:
        """Everything pushed since the last take, oldest first (consumer thread)."""
        self._ready.clear()  # before the swap: a push after it sets it again, none is missed
        with self._lock:
            if not self._buf:
                return []
            out = list(self._buf)
            self._buf.clear()
        return out

    def counts(self) -> tuple[int, int, int]:
        """``(arrived, dropped, pending)`` read together (pending: pushed, not taken yet), so that
        ``arrived = taken + dropped + pending`` holds at the moment of reading (any thread)."""
        with self._lock:
            return self.arrived, self.dropped, len(self._buf)

    def close(self) -> None:
        """No more pushes count; a waiting consumer wakes (and sees ``closed``)."""
        self.closed = True
        self._ready.set()


@runtime_checkable
class Subscriber(Protocol):
    """A subscription for a receiver thread of its own: every sample goes, stamped on arrival, into
    ``ring`` (:class:`ArrivalRing`, never blocking the transport); ``closed`` once the
    subscription ended (undeclared, or the session closed under it)."""

    key: str
    ring: ArrivalRing

    @property
    def closed(self) -> bool: ...

    def close(self) -> None: ...


@runtime_checkable
class LivelinessWatch(Protocol):
    """Tracks the liveliness tokens matching a key expression (polled, no callbacks); ``alive``
    while at least one is declared somewhere."""

    key: str

    @property
    def alive(self) -> bool: ...

    @property
    def alive_keys(self) -> frozenset[str]: ...

    def close(self) -> None: ...


@runtime_checkable
class Token(Protocol):
    key: str

    def undeclare(self) -> None: ...


@runtime_checkable
class TransportLike(Protocol):
    """What the daemons use: satisfied by :class:`Transport` and :class:`MemoryTransport`."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    @property
    def is_open(self) -> bool: ...

    def publisher(self, key: str, *, priority: str = "real_time", express: bool = True) -> Publisher: ...

    def subscribe(self, key: str, capacity: int = 256) -> Inbox: ...

    def subscriber(self, key: str, capacity: int = 256) -> Subscriber: ...

    def declare_token(self, key: str) -> Token: ...

    def watch_liveliness(self, key: str) -> LivelinessWatch: ...

    def peers(self) -> list[str]: ...


def _check_priority(priority: str) -> None:
    if priority not in PRIORITIES:
        raise ValueError(f"priority must be one of {', '.join(PRIORITIES)}, got {priority!r}")


def _check_capacity(capacity: int) -> None:
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity must be a positive integer, got {capacity!r}")


H = TypeVar("H")


class TransportBase:
    """What both transports share: the handles they handed out, closed with them (newest
    first), and the context manager."""

    def __init__(self) -> None:
        self._owned: list[Any] = []

    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def _own(self, handle: H) -> H:
        self._owned.append(handle)
        return handle

    def _close_owned(self) -> None:
        for obj in reversed(self._owned):
            obj.close()
        self._owned.clear()

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
