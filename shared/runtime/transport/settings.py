"""How a daemon (or the router) joins the Zenoh network: :class:`TransportConfig`, its checks,
its command-line flags and its translation into a ``zenoh.Config``.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

import zenoh
from teleop.shared.config import ConfigError, check, field_spec
from teleop.shared.runtime.transport.interface import _check_side, validate_session

Mode = Literal["peer", "client", "router"]
MODES: tuple[str, ...] = ("peer", "client", "router")

#: The remote station listens here by default; the local station connects to it.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws", "wss"})
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<rest>[^?#]+)(?P<tail>[?#].*)?$")
_HOSTPORT_RE = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.%a-zA-Z0-9]+\]|[^:\[\]/\s]+):(?P<port>\d+)$")


def validate_endpoint(endpoint: str, *, field_name: str, listen: bool) -> str:
    """Check a Zenoh locator ``proto/address:port[?metadata][#config]`` (address: a host name, IPv4
    or bracketed IPv6; port 0 only to listen; non-IP protocols such as ``unixsock-stream/PATH``
    only need an address). Raises :class:`ConfigError`."""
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
    """How one daemon (or the router) joins the Zenoh network. Empty fields fall back to the
    ``config_file`` (if any), then to the defaults below; explicit fields win over the file."""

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
        "zenoh's 2 lost 0.3-1.1 % of the messages, 16 lost none (teleop-bench-transport)")  # fmt: skip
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
    endpoint = "listen" if _check_side(side) == "remote" else "connect"
    return TransportConfig(**{endpoint: (DEFAULT_ENDPOINT,), **overrides})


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
    retry = {"period_init_ms": cfg.retry_period_init_ms, "period_max_ms": cfg.retry_period_max_ms}
    _insert(config, "connect/retry", retry)
    _insert(config, "scouting/multicast/enabled", cfg.multicast_scouting)
    tls = "transport/link/tls/"
    optional = {  # inserted when not None (validate_transport_config: cert and key come together)
        "transport/link/tx/lease": cfg.lease_ms,
        "transport/link/tx/queue/size/real_time": cfg.tx_queue_real_time,
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop": cfg.wait_before_drop_us,
        f"{tls}root_ca_certificate": cfg.root_ca,
        f"{tls}listen_private_key": cfg.key,
        f"{tls}listen_certificate": cfg.cert,
        f"{tls}connect_private_key": cfg.key,
        f"{tls}connect_certificate": cfg.cert,
        f"{tls}enable_mtls": True if cfg.enable_mtls else None,
        f"{tls}verify_name_on_connect": cfg.verify_name_on_connect,
        "access_control": dict(cfg.access_control) if cfg.access_control is not None else None,
    }
    for key, value in optional.items():
        if value is not None:
            _insert(config, key, value)
    return config


def add_transport_args(
    parser: argparse.ArgumentParser, *, connect: str = "none", listen: str = "none", tls: str = "none"
) -> argparse.ArgumentParser:
    """Add the zenoh-python example style flags (all default to None = "not given"); ``connect``,
    ``listen`` and ``tls`` say in the help what the command does without them."""
    g = parser.add_argument_group("transport (Zenoh)")
    repeat = {"action": "append", "metavar": "ENDPOINT"}
    flags: list[tuple[tuple[str, ...], dict[str, Any], str]] = [
        (("--mode", "-m"), {"choices": MODES}, "zenoh mode (default peer)"),
        (
            ("--connect", "-e"),
            repeat,
            f"endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; default: {connect})",
        ),
        (("--listen", "-l"), repeat, f"endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default: {listen})"),
        (
            ("--config", "-c"),
            {"metavar": "FILE"},
            "zenoh JSON5 config file; without --connect/--listen its endpoints replace the defaults (default: none)",
        ),
        (("--session",), {"metavar": "NAME"}, "key prefix teleop/NAME/... (default: default)"),
        (
            ("--multicast-scouting",),
            {"dest": "multicast_scouting", "action": "store_true"},
            "discover peers by UDP multicast (off by default)",
        ),
        (
            ("--no-multicast-scouting",),
            {"dest": "multicast_scouting", "action": "store_false"},
            "disable multicast scouting (the default)",
        ),
        (
            ("--low-latency-runtime",),
            {"action": "store_true"},
            "merge zenoh's runtime threads into one (ZENOH_RUNTIME)",
        ),
        (("--lease-ms",), {"type": int}, "link lease [ms] (default: zenoh's, 10000)"),
        (
            ("--tx-queue",),
            {"dest": "tx_queue_real_time", "type": int},
            "REAL_TIME transmit queue [batches, 1-16] (default 16; zenoh's own: 2)",
        ),
        (("--tls-root-ca",), {"metavar": "PEM"}, f"CA certificate (default: {tls})"),
        (("--tls-cert",), {"metavar": "PEM"}, f"this process's certificate (default: {tls})"),
        (("--tls-key",), {"metavar": "PEM"}, f"this process's private key (default: {tls})"),
        (("--tls-mtls",), {"dest": "enable_mtls", "action": "store_true"}, "mutual TLS (require client certificates)"),
    ]
    for names, kwargs, text in flags:
        options: dict[str, Any] = {"default": None, **kwargs}
        g.add_argument(*names, **options, help=text)
    return parser


def transport_config_from_args(
    args: argparse.Namespace, side: str | None, *, base: TransportConfig | None = None
) -> TransportConfig:
    """Apply the flags of :func:`add_transport_args` over ``base`` (or the default of ``side``: "local",
    "remote", or None for neither, the router). ``--config`` without ``--connect``/``--listen`` clears
    the default endpoints, so that the file's apply."""
    if base is None:
        base = default_for_side(side) if side is not None else TransportConfig()
    changes: dict[str, Any] = {}
    config_file = getattr(args, "config", None)
    if config_file is not None:
        changes["config_file"] = config_file
        changes["connect"] = ()
        changes["listen"] = ()
    renamed = {"tls_root_ca": "root_ca", "tls_cert": "cert", "tls_key": "key"}
    plain = ("mode", "session", "multicast_scouting", "low_latency_runtime", "lease_ms", "tx_queue_real_time")
    for name in (*plain, *renamed, "enable_mtls", "connect", "listen"):
        value = getattr(args, name, None)
        if value is not None:
            changes[renamed.get(name, name)] = tuple(value) if name in ("connect", "listen") else value
    if changes.get("mode", base.mode) == "client" and getattr(args, "listen", None) is None:
        changes["listen"] = ()  # a client reaches the others through its router: no default listener
    cfg = replace(base, **changes)
    validate_transport_config(cfg)
    return cfg
