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
