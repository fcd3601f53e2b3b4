"""Zenoh sessions, publishers and subscribers: the only network code of the project.

Two implementations of one small interface (:class:`TransportLike`, DESIGN principle 5):

- :class:`Transport` wraps a ``zenoh.Session`` (eclipse-zenoh 1.10): publishers that never
  block (``CongestionControl.DROP``, ``Priority.REAL_TIME``, ``express=True``), subscribers
  backed by ``zenoh.handlers.RingChannel`` that the control tick polls with ``try_recv``
  (no Python callback runs on the hot path: principle 6), liveliness tokens and watches.
- :class:`MemoryTransport` does the same in-process through a shared :class:`MemoryHub`, for
  tests and the offline simulator (no network, no threads, deterministic delivery order).

Key expressions (one session name per experiment)::

    teleop/{session}/{side}/state    joint state, published by ``side`` (1 kHz)
    teleop/{session}/{side}/clock    clock ping-pong messages sent by ``side``
    teleop/{session}/{side}/alive    liveliness token of ``side``'s daemon
    teleop/{session}/{side}/status   ``side``'s status record, once a second (JSON, shared/runtime/status.py)
    teleop/{session}/operator/setpoint   an external operator's set-points (JSON, shared/core/operator_input.py)
    teleop/{session}/operator/feedback   what the local station sends back to it (felt torque, mode)

Payloads are plain ``bytes``; the wire format (shared/protocol/wire.py) is not this module's business.
Each message carries its own send time: ``sample.timestamp`` is no use for one-way delay.

Runtime threads: setting ``low_latency_runtime=True`` exports :data:`LOW_LATENCY_RUNTIME` as
``ZENOH_RUNTIME`` before this process opens its first session. Zenoh reads that variable once,
when its runtime starts, which is at the first ``zenoh.open`` (not at ``import zenoh``);
afterwards it has no effect (see :func:`apply_low_latency_runtime`). An explicitly exported
``ZENOH_RUNTIME`` is never overwritten. Measured effect: ``tools/bench_transport.py``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import threading
import warnings
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol, runtime_checkable

import zenoh
from teleop.shared.config import ConfigError, check, field_spec

__all__ = [
    "DEFAULT_ENDPOINT",
    "LOW_LATENCY_RUNTIME",
    "MODES",
    "SIDES",
    "ConfigError",
    "Inbox",
    "LivelinessWatch",
    "MemoryHub",
    "MemoryTransport",
    "Publisher",
    "Subscriber",
    "Transport",
    "TransportClosedError",
    "TransportConfig",
    "TransportLike",
    "ZenohTransport",
    "add_transport_args",
    "apply_low_latency_runtime",
    "build_zenoh_config",
    "configured_endpoints",
    "clock_key",
    "default_for_side",
    "liveliness_key",
    "operator_key",
    "state_key",
    "status_key",
    "transport_config_from_args",
    "validate_endpoint",
    "validate_session",
]

Mode = Literal["peer", "client", "router"]
MODES: tuple[str, ...] = ("peer", "client", "router")
SIDES: tuple[str, ...] = ("local", "remote")

#: The remote station listens here by default; the local station connects to it.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: All of a session's runtime pools handed over to one ``app`` worker thread (docs/FACTS.md:
#: loopback RTT p50 ~300 -> ~250 us, p99 ~3-4 ms -> ~0.8 ms on a 2-vCPU VM).
LOW_LATENCY_RUNTIME = (
    "(rx:(handover:app),tx:(handover:app),acc:(handover:app),net:(handover:app),app:(worker_threads:1))"
)

_PRIORITIES: dict[str, zenoh.Priority] = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}

# --------------------------------------------------------------------------------------------
# Errors, logging, runtime
# --------------------------------------------------------------------------------------------


class TransportClosedError(RuntimeError):
    """A put or declaration was attempted on a transport that is not open."""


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
# Configuration
# --------------------------------------------------------------------------------------------

_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws", "wss"})
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<rest>[^?#]+)(?P<tail>[?#].*)?$")
_HOSTPORT_RE = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.%a-zA-Z0-9]+\]|[^:\[\]/\s]+):(?P<port>\d+)$")


def validate_endpoint(endpoint: str, *, field_name: str, listen: bool) -> str:
    """Check a Zenoh locator ``proto/address:port[?metadata][#config]``.

    ``address`` is a host name, an IPv4 address or a bracketed IPv6 address. Port 0 is only
    accepted on listen endpoints (ephemeral port). ``unixsock-stream/PATH`` and other
    non-IP protocols only need a non-empty address. Raises :class:`ConfigError`.
    """
    if not isinstance(endpoint, str):
        raise ConfigError(field_name, f"endpoint must be a string, got {type(endpoint).__name__}")
    m = _ENDPOINT_RE.match(endpoint)
    if m is None:
        raise ConfigError(field_name, f"endpoint {endpoint!r} is not of the form proto/address:port")
    proto, rest = m.group("proto"), m.group("rest")
    if proto not in _IP_PROTOCOLS:
        return endpoint
    hp = _HOSTPORT_RE.match(rest)
    if hp is None:
        raise ConfigError(
            field_name,
            f"endpoint {endpoint!r}: expected {proto}/address:port (IPv6 addresses in brackets, e.g. tcp/[::1]:7447)",
        )
    port = int(hp.group("port"))
    if port > 65535 or (port == 0 and not listen):
        raise ConfigError(field_name, f"endpoint {endpoint!r}: port {port} out of range")
    return endpoint


@dataclass(frozen=True)
class TransportConfig:
    """How one daemon (or the router) joins the Zenoh network.

    Fields that are left empty fall back to the ``config_file`` (if any), then to the
    defaults below; explicit fields always win over the file. :func:`validate_transport_config`
    checks it (each field against its spec, then the rules between fields).
    """

    mode: Mode = field_spec("peer", help='Zenoh mode: "peer" (direct link), "client" (through a router) or "router"')
    connect: tuple[str, ...] = field_spec((), help='endpoints to connect to, e.g. ("tcp/127.0.0.1:7447",)')
    listen: tuple[str, ...] = field_spec((), help="endpoints to listen on; empty and no config_file: do not listen")
    config_file: str | None = field_spec(None, help="a Zenoh JSON5 configuration to start from "
        "(https://zenoh.io/docs/manual/configuration)")  # fmt: skip
    session: str = field_spec("default", help="experiment name, the second chunk of every key (no / * $ ? #)")
    multicast_scouting: bool = field_spec(False, help="discover peers by UDP multicast (off: endpoints are explicit)")
    retry_period_init_ms: int = field_spec(50, unit="ms", gt=0, help="connect/retry/period_init_ms: first "
        "reconnect attempt after a link loss")  # fmt: skip
    retry_period_max_ms: int = field_spec(200, unit="ms", gt=0, help="connect/retry/period_max_ms: longest wait "
        "between reconnect attempts (>= retry_period_init_ms)")  # fmt: skip
    lease_ms: int | None = field_spec(None, unit="ms", gt=0, help="transport/link/tx/lease: how soon a frozen peer "
        "is declared dead (None: zenoh's 10 s)")  # fmt: skip
    tx_queue_real_time: int | None = field_spec(16, unit="batches", ge=1, le=16, help="transport/link/tx/queue/"
        "size/real_time (None: zenoh's 2). With express=True every put is one batch, so a transmit stall longer "
        "than this many messages (plus wait_before_drop_us) drops the newest puts: at 1 kHz on a loaded 2-vCPU VM "
        "zenoh's 2 lost 0.3-1.1 % of the messages, 16 lost none (bench_transport)")  # fmt: skip
    wait_before_drop_us: int | None = field_spec(None, unit="us", ge=0, help=".../congestion_control/drop/"
        "wait_before_drop (None: zenoh's 1000): how long a put may wait for queue space before its message is "
        "dropped (bounds the time put takes)")  # fmt: skip
    low_latency_runtime: bool = field_spec(False, help="merge Zenoh's runtime pools into one thread "
        "(LOW_LATENCY_RUNTIME)")  # fmt: skip
    root_ca: str | None = field_spec(None, help="PEM file of the CA that signs the peers' certificates (tls/)")
    cert: str | None = field_spec(None, help="PEM certificate of this process, used both to listen and to connect")
    key: str | None = field_spec(None, help="PEM private key matching cert")
    enable_mtls: bool = field_spec(False, help="require and present client certificates (mutual TLS)")
    verify_name_on_connect: bool | None = field_spec(None, help="check the server certificate's name against the "
        "endpoint address (None: Zenoh's default, on)")  # fmt: skip
    access_control: Mapping[str, Any] | None = field_spec(None, compare=False, help="Zenoh access_control "
        "section passed through verbatim (rules, subjects, policies)")  # fmt: skip


def default_for_side(side: str, **overrides: Any) -> TransportConfig:
    """Default configuration: the remote listens on :data:`DEFAULT_ENDPOINT`, the local connects."""
    _check_side(side)
    if side == "remote":
        base = TransportConfig(listen=(DEFAULT_ENDPOINT,))
    else:
        base = TransportConfig(connect=(DEFAULT_ENDPOINT,))
    return replace(base, **overrides) if overrides else base


def validate_transport_config(cfg: TransportConfig) -> None:
    """Raise :class:`ConfigError` on a configuration that cannot work."""
    check(cfg, "transport")
    validate_session(cfg.session)
    for i, ep in enumerate(cfg.connect):
        validate_endpoint(ep, field_name=f"transport.connect[{i}]", listen=False)
    for i, ep in enumerate(cfg.listen):
        validate_endpoint(ep, field_name=f"transport.listen[{i}]", listen=True)
    if cfg.mode == "client" and not cfg.connect and not cfg.config_file and not (cfg.multicast_scouting):
        raise ConfigError("transport.connect", "client mode needs a router endpoint to connect to")
    if cfg.retry_period_max_ms < cfg.retry_period_init_ms:
        raise ConfigError("transport.retry_period_max_ms", "must be >= retry_period_init_ms")
    if (cfg.cert is None) != (cfg.key is None):
        raise ConfigError("transport.tls", "cert and key must be given together")
    if cfg.enable_mtls and (cfg.cert is None or cfg.root_ca is None):
        raise ConfigError("transport.tls", "enable_mtls needs root_ca, cert and key")
    if any(ep.startswith("tls/") for ep in cfg.listen) and cfg.cert is None and not cfg.config_file:
        raise ConfigError("transport.listen", "a tls/ listen endpoint needs cert and key")
    if cfg.access_control is not None:
        if not isinstance(cfg.access_control, Mapping):
            raise ConfigError("transport.access_control", "must be a table")
        try:
            json.dumps(cfg.access_control)
        except (TypeError, ValueError) as exc:
            raise ConfigError("transport.access_control", f"not JSON-serialisable: {exc}") from exc


def tls_section(cfg: TransportConfig) -> dict[str, Any]:
    """The ``transport/link/tls`` keys implied by ``cfg`` (empty when no TLS field is set)."""
    tls: dict[str, Any] = {}
    if cfg.root_ca is not None:
        tls["root_ca_certificate"] = cfg.root_ca
    if cfg.cert is not None and cfg.key is not None:
        tls["listen_private_key"] = cfg.key
        tls["listen_certificate"] = cfg.cert
        tls["connect_private_key"] = cfg.key
        tls["connect_certificate"] = cfg.cert
    if cfg.enable_mtls:
        tls["enable_mtls"] = True
    if cfg.verify_name_on_connect is not None:
        tls["verify_name_on_connect"] = cfg.verify_name_on_connect
    return tls


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh.{key.replace('/', '.')}", str(exc).split(" at /")[0]) from exc


def build_zenoh_config(cfg: TransportConfig) -> zenoh.Config:
    """Translate ``cfg`` into a ``zenoh.Config`` (via ``insert_json5``); raises ConfigError."""
    validate_transport_config(cfg)
    if cfg.config_file:
        try:
            config = zenoh.Config.from_file(cfg.config_file)
        except (zenoh.ZError, OSError) as exc:
            raise ConfigError("transport.config_file", f"{cfg.config_file}: {exc}") from exc
    else:
        config = zenoh.Config()
    _insert(config, "mode", cfg.mode)
    if cfg.connect or not cfg.config_file:
        _insert(config, "connect/endpoints", list(cfg.connect))
    if cfg.listen or not cfg.config_file:
        _insert(config, "listen/endpoints", list(cfg.listen))
    _insert(
        config,
        "connect/retry",
        {"period_init_ms": cfg.retry_period_init_ms, "period_max_ms": cfg.retry_period_max_ms},
    )
    _insert(config, "scouting/multicast/enabled", cfg.multicast_scouting)
    if cfg.lease_ms is not None:
        _insert(config, "transport/link/tx/lease", cfg.lease_ms)
    if cfg.tx_queue_real_time is not None:
        _insert(config, "transport/link/tx/queue/size/real_time", cfg.tx_queue_real_time)
    if cfg.wait_before_drop_us is not None:
        _insert(
            config,
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            cfg.wait_before_drop_us,
        )
    for key, value in tls_section(cfg).items():
        _insert(config, f"transport/link/tls/{key}", value)
    if cfg.access_control is not None:
        _insert(config, "access_control", dict(cfg.access_control))
    return config


def add_transport_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the zenoh-python example style flags (all default to None = "not given")."""
    g = parser.add_argument_group("transport (Zenoh)")
    g.add_argument("--mode", "-m", choices=MODES, default=None, help="zenoh mode (default peer)")
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        "-l",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    g.add_argument("--config", "-c", default=None, metavar="FILE", help="zenoh JSON5 config file")
    g.add_argument("--session", default=None, metavar="NAME", help="key prefix teleop/NAME/...")
    g.add_argument(
        "--multicast-scouting",
        dest="multicast_scouting",
        action="store_true",
        default=None,
        help="discover peers by UDP multicast (off by default)",
    )
    g.add_argument(
        "--no-multicast-scouting",
        dest="multicast_scouting",
        action="store_false",
        help="disable multicast scouting (the default)",
    )
    g.add_argument(
        "--low-latency-runtime",
        dest="low_latency_runtime",
        action="store_true",
        default=None,
        help="merge zenoh's runtime threads into one (ZENOH_RUNTIME)",
    )
    g.add_argument("--lease-ms", type=int, default=None, help="link lease [ms] (zenoh: 10000)")
    g.add_argument(
        "--tx-queue",
        dest="tx_queue_real_time",
        type=int,
        default=None,
        help="REAL_TIME transmit queue [batches, 1-16] (default 16; zenoh's own: 2)",
    )
    g.add_argument("--tls-root-ca", default=None, metavar="PEM", help="CA certificate")
    g.add_argument("--tls-cert", default=None, metavar="PEM", help="this process's certificate")
    g.add_argument("--tls-key", default=None, metavar="PEM", help="this process's private key")
    g.add_argument(
        "--tls-mtls",
        dest="enable_mtls",
        action="store_true",
        default=None,
        help="mutual TLS (require client certificates)",
    )
    return parser


def transport_config_from_args(
    args: argparse.Namespace, side: str | None, *, base: TransportConfig | None = None
) -> TransportConfig:
    """Apply the flags of :func:`add_transport_args` over ``base`` (or the side's default).

    ``side`` is "local" | "remote", or None for a process that is neither (the router).
    ``--config`` without ``--connect``/``--listen`` clears the side's default endpoints so
    that the file's endpoints apply.
    """
    if base is None:
        base = default_for_side(side) if side is not None else TransportConfig()
    changes: dict[str, Any] = {}
    config_file = getattr(args, "config", None)
    if config_file is not None:
        changes["config_file"] = config_file
        changes["connect"] = ()
        changes["listen"] = ()
    simple = {
        "mode": "mode",
        "session": "session",
        "multicast_scouting": "multicast_scouting",
        "low_latency_runtime": "low_latency_runtime",
        "lease_ms": "lease_ms",
        "tx_queue_real_time": "tx_queue_real_time",
        "tls_root_ca": "root_ca",
        "tls_cert": "cert",
        "tls_key": "key",
        "enable_mtls": "enable_mtls",
    }
    for arg_name, field_name in simple.items():
        value = getattr(args, arg_name, None)
        if value is not None:
            changes[field_name] = value
    for name in ("connect", "listen"):
        value = getattr(args, name, None)
        if value is not None:
            changes[name] = tuple(value)
    if changes.get("mode", base.mode) == "client" and getattr(args, "listen", None) is None:
        changes["listen"] = ()  # a client reaches the others through its router: no default listener
    cfg = replace(base, **changes)
    validate_transport_config(cfg)
    return cfg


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
    if priority not in _PRIORITIES:
        raise ValueError(f"priority must be one of {', '.join(_PRIORITIES)}, got {priority!r}")


def _check_capacity(capacity: int) -> None:
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity must be a positive integer, got {capacity!r}")


# --------------------------------------------------------------------------------------------
# Zenoh implementation
# --------------------------------------------------------------------------------------------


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


ZenohTransport = Transport


# --------------------------------------------------------------------------------------------
# In-memory implementation
# --------------------------------------------------------------------------------------------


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


def configured_endpoints(config: zenoh.Config, which: str, mode: str) -> list[str]:
    """The ``which`` ("listen" | "connect") endpoints of a zenoh config for ``mode``.

    Zenoh accepts a plain list or a per-mode table (``{router: [...], peer: [...]}``).
    """
    raw = json.loads(config.get_json(f"{which}/endpoints"))
    if isinstance(raw, dict):
        raw = raw.get(mode) or []
    return [str(e) for e in (raw or [])]
