"""The in-memory :class:`~teleop.shared.runtime.transport.interface.TransportLike`.

:class:`MemoryTransport` does in one process, through a shared :class:`MemoryHub`, what the Zenoh
:class:`Transport` does over the network: for the tests that run whole daemons without sockets.
Delivery is synchronous, on ``put``, in order, on the publisher's thread (it plays Zenoh's RX
thread); every queue drops its oldest payloads beyond ``capacity`` and a subscriber's
:class:`~teleop.shared.runtime.transport.interface.ArrivalRing` stamps each on arrival and counts
what it dropped, as over Zenoh; no delay or loss is emulated (the stations' channels do that:
shared/protocol/channel.py).
"""

from __future__ import annotations

import itertools
import threading
from collections import deque

from teleop.shared.runtime.transport.interface import (
    ArrivalRing,
    TransportBase,
    TransportClosedError,
    _check_capacity,
    _check_priority,
)


def _chunk_match(pattern: list[str], key: list[str]) -> bool:
    if not pattern:
        return not key
    head = pattern[0]
    if head == "**":
        return any(_chunk_match(pattern[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _chunk_match(pattern[1:], key[1:])


def key_matches(pattern: str, key: str) -> bool:
    """Does concrete ``key`` match key expression ``pattern`` (chunks ``*`` and ``**`` only)?"""
    return _chunk_match(pattern.split("/"), key.split("/"))


class MemoryHub:
    """The shared medium of a group of :class:`MemoryTransport` (one per station)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._inboxes: list[_MemoryQueue | _MemorySubscriber] = []
        self._tokens: dict[str, int] = {}
        self._members: dict[str, MemoryTransport] = {}
        self._ids = itertools.count(1)

    def _join(self, inbox: _MemoryQueue | _MemorySubscriber) -> None:
        """Deliver to ``inbox`` from now on (until :meth:`_leave`)."""
        with self._lock:
            self._inboxes.append(inbox)

    def _leave(self, inbox: _MemoryQueue | _MemorySubscriber) -> None:
        with self._lock:
            if inbox in self._inboxes:
                self._inboxes.remove(inbox)

    def _deliver(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = [ib for ib in self._inboxes if key_matches(ib.key, key)]
        for ib in targets:
            ib._push(payload)


class _MemoryPublisher:
    __slots__ = ("key", "_owner", "_closed")

    def __init__(self, key: str, owner: MemoryTransport) -> None:
        self.key = key
        self._owner = owner
        self._closed = False

    def put(self, payload: bytes) -> None:
        if self._closed or not self._owner.is_open:
            raise TransportClosedError(f"put on {self.key}: transport closed")
        self._owner._hub._deliver(self.key, bytes(payload))

    def close(self) -> None:
        self._closed = True


class _MemoryQueue:
    """An ``Inbox``: a bounded queue of received payloads (the oldest drops when full), polled by
    ``drain``; registered with the hub until closed."""

    def __init__(self, key: str, capacity: int, hub: MemoryHub) -> None:
        self.key = key
        self.capacity = capacity
        self._buf: deque[bytes] = deque(maxlen=capacity)
        self._hub = hub
        hub._join(self)

    def _push(self, payload: bytes) -> None:
        self._buf.append(payload)  # deque appends and pops are atomic

    def drain(self) -> list[bytes]:
        buf = self._buf
        return [buf.popleft() for _ in range(len(buf))]

    def close(self) -> None:
        self._hub._leave(self)
        self._buf.clear()


class _MemorySubscriber:
    """A ``Subscriber``: each payload stamped and pushed into ``ring`` on the publisher's thread (the
    :class:`ArrivalRing` Zenoh's callback uses); registered with the hub until closed."""

    def __init__(self, key: str, capacity: int, hub: MemoryHub) -> None:
        self.key = key
        self.ring = ArrivalRing(key, capacity)
        self._hub = hub
        self._push = self.ring.push
        hub._join(self)

    @property
    def closed(self) -> bool:
        return self.ring.closed

    def close(self) -> None:
        self._hub._leave(self)
        self.ring.close()


class _MemoryToken:
    __slots__ = ("key", "_hub", "_declared")

    def __init__(self, key: str, hub: MemoryHub) -> None:
        self.key = key
        self._hub = hub
        self._declared = True
        with hub._lock:
            hub._tokens[key] = hub._tokens.get(key, 0) + 1

    def undeclare(self) -> None:
        if self._declared:
            self._declared = False
            with self._hub._lock:
                self._hub._tokens[self.key] -= 1

    close = undeclare


class _MemoryLivelinessWatch:
    def __init__(self, key: str, hub: MemoryHub) -> None:
        self.key = key
        self._hub = hub
        self._closed = False

    @property
    def alive(self) -> bool:
        return bool(self.alive_keys)

    @property
    def alive_keys(self) -> frozenset[str]:
        if self._closed:
            return frozenset()
        with self._hub._lock:
            return frozenset(k for k, n in self._hub._tokens.items() if n > 0 and key_matches(self.key, k))

    def close(self) -> None:
        self._closed = True


class MemoryTransport(TransportBase):
    """In-process stand-in for :class:`Transport`: same methods, delivery on ``put``; two stations
    share one :class:`MemoryHub` (``MemoryTransport.pair()``)."""

    def __init__(self, hub: MemoryHub | None = None, *, name: str | None = None) -> None:
        super().__init__()
        self._hub = hub if hub is not None else MemoryHub()
        self.zid = name if name is not None else f"mem{next(self._hub._ids)}"
        self._open = False

    @classmethod
    def pair(cls) -> tuple[MemoryTransport, MemoryTransport]:
        """Two transports (local, remote) on a fresh hub, not yet opened."""
        hub = MemoryHub()
        return cls(hub, name="local"), cls(hub, name="remote")

    def open(self) -> None:
        if not self._open:
            self._open = True
            with self._hub._lock:
                self._hub._members[self.zid] = self

    def close(self) -> None:
        if self._open:
            self._open = False
            self._close_owned()
            with self._hub._lock:
                self._hub._members.pop(self.zid, None)

    @property
    def is_open(self) -> bool:
        return self._open

    def _require_open(self) -> None:
        if not self._open:
            raise TransportClosedError("transport is not open")

    def publisher(self, key: str, *, priority: str = "real_time", express: bool = True) -> _MemoryPublisher:
        _check_priority(priority)
        self._require_open()
        return self._own(_MemoryPublisher(key, self))

    def subscribe(self, key: str, capacity: int = 256) -> _MemoryQueue:
        _check_capacity(capacity)
        self._require_open()
        return self._own(_MemoryQueue(key, capacity, self._hub))

    def subscriber(self, key: str, capacity: int = 256) -> _MemorySubscriber:
        _check_capacity(capacity)
        self._require_open()
        return self._own(_MemorySubscriber(key, capacity, self._hub))

    def declare_token(self, key: str) -> _MemoryToken:
        self._require_open()
        return self._own(_MemoryToken(key, self._hub))

    def watch_liveliness(self, key: str, *, capacity: int = 256) -> _MemoryLivelinessWatch:
        self._require_open()
        return self._own(_MemoryLivelinessWatch(key, self._hub))

    def peers(self) -> list[str]:
        if not self._open:
            return []
        with self._hub._lock:
            return [z for z in self._hub._members if z != self.zid]
