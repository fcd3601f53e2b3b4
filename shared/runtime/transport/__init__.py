"""Publish, subscribe and liveliness behind one interface, :class:`TransportLike`, with two
implementations:

- :mod:`.interface`: :class:`TransportLike`, the handles it returns (:class:`Publisher`,
  :class:`Inbox`, :class:`Subscriber`, :class:`Token`, :class:`LivelinessWatch`) and the key
  expressions below;
- :mod:`.zenoh_transport`: :class:`Transport`, over a ``zenoh.Session``;
- :mod:`.memory`: :class:`MemoryTransport`, in one process through a :class:`MemoryHub`, for the
  tests that run whole daemons without sockets;
- :mod:`.settings`: :class:`TransportConfig`, its checks and flags, and its ``zenoh.Config``.

Who uses it: a station daemon through its :class:`~teleop.shared.runtime.station_transport.StationTransport`,
whose receiver threads block in :meth:`Subscriber.recv` and stamp what arrives into queues the
tick drains (the tick never receives from the transport itself); the router and the tools
(``teleop-status``, ``teleop-operator``, the benchmarks), which also poll :class:`Inbox` rings.
The offline simulator (``teleop-sim``) uses no transport: it hands each station's outbox to the
other in lockstep. Zenoh is this project's network, but not its only socket code
(``teleop-bench-transport``'s raw UDP baseline, ``teleop-demo``'s free-port search).

Key expressions (one session name per experiment)::

    teleop/{session}/{side}/state    joint state, published by ``side`` (1 kHz)
    teleop/{session}/{side}/clock    handshake and clock ping-pong messages sent by ``side``
    teleop/{session}/{side}/alive    liveliness token of ``side``'s daemon
    teleop/{session}/{side}/status   ``side``'s status record, once a second (JSON, shared/runtime/status.py)
    teleop/{session}/operator/setpoint   an external operator's set-points (JSON, shared/core/operator_input.py)
    teleop/{session}/operator/feedback   what the local station sends back to it (felt torque, mode)

Payloads are plain ``bytes``; the wire format (shared/protocol/wire.py) is not this package's
business. Each message carries its own send time: ``sample.timestamp`` is no use for one-way delay.
"""

from teleop.shared.config import ConfigError
from teleop.shared.runtime.transport.interface import (
    OPERATOR_CHANNELS,
    PRIORITIES,
    Inbox,
    LivelinessWatch,
    Publisher,
    Subscriber,
    Token,
    TransportClosedError,
    TransportLike,
    clock_key,
    liveliness_key,
    operator_key,
    state_key,
    status_key,
    validate_session,
)
from teleop.shared.runtime.transport.memory import MemoryHub, MemoryTransport, key_matches
from teleop.shared.runtime.transport.settings import (
    DEFAULT_ENDPOINT,
    MODES,
    Mode,
    TransportConfig,
    add_transport_args,
    build_zenoh_config,
    default_for_side,
    tls_section,
    transport_config_from_args,
    validate_endpoint,
    validate_transport_config,
)
from teleop.shared.runtime.transport.zenoh_transport import (
    LOW_LATENCY_RUNTIME,
    Transport,
    apply_low_latency_runtime,
    configured_endpoints,
)

__all__ = [
    "DEFAULT_ENDPOINT",
    "LOW_LATENCY_RUNTIME",
    "MODES",
    "OPERATOR_CHANNELS",
    "PRIORITIES",
    "ConfigError",
    "Inbox",
    "LivelinessWatch",
    "MemoryHub",
    "MemoryTransport",
    "Mode",
    "Publisher",
    "Subscriber",
    "Token",
    "Transport",
    "TransportClosedError",
    "TransportConfig",
    "TransportLike",
    "add_transport_args",
    "apply_low_latency_runtime",
    "build_zenoh_config",
    "clock_key",
    "configured_endpoints",
    "default_for_side",
    "key_matches",
    "liveliness_key",
    "operator_key",
    "state_key",
    "status_key",
    "tls_section",
    "transport_config_from_args",
    "validate_endpoint",
    "validate_session",
    "validate_transport_config",
]
