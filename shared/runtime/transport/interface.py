"""The one interface the daemons use, :class:`TransportLike`, with the handles it hands out and
the key expressions both implementations share.

``put`` never blocks (a message is dropped under congestion); an :class:`Inbox` is polled
(``drain``), a :class:`Subscriber` blocks a receiver thread of its own (``recv``); liveliness is
polled (no callbacks).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from teleop.shared.config import ConfigError
from teleop.shared.side import SIDES

#: Publisher priorities (Zenoh's, by name); the Zenoh implementation maps them.
PRIORITIES = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background")


class TransportClosedError(RuntimeError):
    """A put or declaration was attempted on a transport that is not open."""


# --------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------

_FORBIDDEN_CHUNK_CHARS = frozenset("/*$?#")


def validate_session(session: str, *, field_name: str = "transport.session") -> str:
    """Return ``session`` if it is a usable single key chunk, else raise :class:`ConfigError`.

    Refused: empty, leading/trailing whitespace, or any of ``/ * $ ? #``.
    """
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


def state_key(session: str, side: str) -> str:
    """Key on which ``side`` ("local" | "remote") publishes its joint state."""
    return f"teleop/{validate_session(session)}/{_check_side(side)}/state"


def clock_key(session: str, side: str) -> str:
    """Key on which ``side`` publishes its clock pings and pongs (NTP-style ping-pong)."""
    return f"teleop/{validate_session(session)}/{_check_side(side)}/clock"


def liveliness_key(session: str, side: str) -> str:
    """Key of the liveliness token declared by ``side``'s daemon."""
    return f"teleop/{validate_session(session)}/{_check_side(side)}/alive"


def status_key(session: str, side: str) -> str:
    """Key on which ``side``'s daemon publishes its status record once a second."""
    return f"teleop/{validate_session(session)}/{_check_side(side)}/status"


OPERATOR_CHANNELS = ("setpoint", "feedback")


def operator_key(session: str, channel: str = "setpoint") -> str:
    """``teleop/{session}/operator/setpoint`` (an external operator's set-points, read by the
    local station) or ``.../operator/feedback`` (what the local station sends back)."""
    if channel not in OPERATOR_CHANNELS:
        raise ConfigError("operator", f"channel must be one of {', '.join(OPERATOR_CHANNELS)}, got {channel!r}")
    return f"teleop/{validate_session(session)}/operator/{channel}"


# --------------------------------------------------------------------------------------------
# The interface
# --------------------------------------------------------------------------------------------


@runtime_checkable
class Publisher(Protocol):
    """Sends bytes on one key. ``put`` never blocks (messages are dropped under congestion)."""

    key: str

    def put(self, payload: bytes) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Inbox(Protocol):
    """Bounded buffer of received payloads; the oldest are dropped when it is full."""

    key: str
    capacity: int

    def drain(self) -> list[bytes]:
        """All payloads received since the last drain, oldest first (empty after close)."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Subscriber(Protocol):
    """A blocking subscription, for a receiver thread of its own."""

    key: str

    def recv(self) -> bytes:
        """The next payload; blocks. Raises :class:`TransportClosedError` once closed."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class LivelinessWatch(Protocol):
    """Tracks the liveliness tokens matching a key expression (polled, no callbacks)."""

    key: str

    @property
    def alive(self) -> bool:
        """True while at least one matching token is declared somewhere."""
        ...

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
