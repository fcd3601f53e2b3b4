"""The in-memory implementation of :class:`~teleop.shared.runtime.transport.interface.TransportLike`.

:class:`MemoryTransport` does in one process what the Zenoh :class:`Transport` does over the
network, through a shared :class:`MemoryHub`: for the tests that run whole daemons without
sockets. Delivery is synchronous, on ``put``, in order; no delay or loss is emulated here (the
stations' channels do that: shared/protocol/channel.py).
"""

from __future__ import annotations

import itertools
import threading
from collections import deque
from typing import Any

from teleop.shared.runtime.transport.interface import TransportClosedError, _check_capacity, _check_priority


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
        self._inboxes: list[_MemoryInbox | _MemorySubscriber] = []
        self._tokens: dict[str, int] = {}
        self._members: dict[str, MemoryTransport] = {}
        self._ids = itertools.count(1)

    def _deliver(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = [ib for ib in self._inboxes if key_matches(ib.key, key)]
        for ib in targets:
            ib._push(payload)

    def _alive_keys(self, pattern: str) -> frozenset[str]:
        with self._lock:
            alive = [k for k, n in self._tokens.items() if n > 0 and key_matches(pattern, k)]
        return frozenset(alive)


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


class _MemoryInbox:
    __slots__ = ("key", "capacity", "_buf", "_hub", "_closed")

    def __init__(self, key: str, capacity: int, hub: MemoryHub) -> None:
        self.key = key
        self.capacity = capacity
        self._buf: deque[bytes] = deque(maxlen=capacity)  # drops the oldest, like RingChannel
        self._hub = hub
        self._closed = False

    def _push(self, payload: bytes) -> None:
        self._buf.append(payload)

    def drain(self) -> list[bytes]:
        out: list[bytes] = []
        buf = self._buf
        while buf:
            out.append(buf.popleft())
        return out

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with self._hub._lock:
                if self in self._hub._inboxes:
                    self._hub._inboxes.remove(self)
            self._buf.clear()


class _MemorySubscriber:
    """A bounded in-memory queue with a blocking ``recv`` (the oldest payload drops when full)."""

    def __init__(self, key: str, capacity: int, hub: MemoryHub) -> None:
        self.key = key
        self.capacity = capacity
        self._buf: deque[bytes] = deque(maxlen=capacity)
        self._cond = threading.Condition()
        self._hub = hub
        self._closed = False

    def _push(self, payload: bytes) -> None:
        with self._cond:
            self._buf.append(payload)
            self._cond.notify()

    def recv(self) -> bytes:
        with self._cond:
            while not self._buf:
                if self._closed:
                    raise TransportClosedError(f"recv on {self.key}: closed")
                self._cond.wait()
            return self._buf.popleft()

    def close(self) -> None:
        with self._hub._lock:
            if self in self._hub._inboxes:
                self._hub._inboxes.remove(self)
        with self._cond:
            self._closed = True
            self._buf.clear()
            self._cond.notify_all()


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

    def close(self) -> None:
        self.undeclare()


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
        return frozenset() if self._closed else self._hub._alive_keys(self.key)

    def close(self) -> None:
        self._closed = True


class MemoryTransport:
    """In-process stand-in for :class:`Transport`: same methods, delivery on ``put``.

    Two stations share one :class:`MemoryHub` (``MemoryTransport.pair()``). Delivery is
    synchronous and in order; inboxes drop their oldest payloads beyond ``capacity``. Delay
    and loss are not emulated here (shared/protocol/channel.py does that).
    """

    def __init__(self, hub: MemoryHub | None = None, *, name: str | None = None) -> None:
        self._hub = hub if hub is not None else MemoryHub()
        self.zid = name if name is not None else f"mem{next(self._hub._ids)}"
        self._open = False
        self._owned: list[Any] = []

    @classmethod
    def pair(cls) -> tuple[MemoryTransport, MemoryTransport]:
        """Two transports (local, remote) on a fresh hub, not yet opened."""
        hub = MemoryHub()
        return cls(hub, name="local"), cls(hub, name="remote")

    @property
    def hub(self) -> MemoryHub:
        return self._hub

    def open(self) -> None:
        if not self._open:
            self._open = True
            with self._hub._lock:
                self._hub._members[self.zid] = self

    def close(self) -> None:
        if self._open:
            self._open = False
            for obj in reversed(self._owned):
                obj.close()
            self._owned.clear()
            with self._hub._lock:
                self._hub._members.pop(self.zid, None)

    def __enter__(self) -> MemoryTransport:
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._open

    def _require_open(self) -> None:
        if not self._open:
            raise TransportClosedError("transport is not open")

    def publisher(self, key: str, *, priority: str = "real_time", express: bool = True) -> _MemoryPublisher:
        _check_priority(priority)
        self._require_open()
        pub = _MemoryPublisher(key, self)
        self._owned.append(pub)
        return pub

    def subscribe(self, key: str, capacity: int = 256) -> _MemoryInbox:
        _check_capacity(capacity)
        self._require_open()
        inbox = _MemoryInbox(key, capacity, self._hub)
        with self._hub._lock:
            self._hub._inboxes.append(inbox)
        self._owned.append(inbox)
        return inbox

    def subscriber(self, key: str, capacity: int = 256) -> _MemorySubscriber:
        _check_capacity(capacity)
        self._require_open()
        sub = _MemorySubscriber(key, capacity, self._hub)
        with self._hub._lock:
            self._hub._inboxes.append(sub)
        self._owned.append(sub)
        return sub

    def declare_token(self, key: str) -> _MemoryToken:
        self._require_open()
        token = _MemoryToken(key, self._hub)
        self._owned.append(token)
        return token

    def watch_liveliness(self, key: str, *, capacity: int = 256) -> _MemoryLivelinessWatch:
        self._require_open()
        watch = _MemoryLivelinessWatch(key, self._hub)
        self._owned.append(watch)
        return watch

    def peers(self) -> list[str]:
        if not self._open:
            return []
        with self._hub._lock:
            return [z for z in self._hub._members if z != self.zid]

    def routers(self) -> list[str]:
        return []
