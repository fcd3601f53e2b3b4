"""Publish, subscribe and liveliness behind one interface: :mod:`.interface` (:class:`TransportLike`,
its handles, the key expressions), :mod:`.zenoh_transport` (:class:`Transport`, over a
``zenoh.Session``), :mod:`.memory` (:class:`MemoryTransport`, in one process, for tests that run
whole daemons without sockets) and :mod:`.settings` (:class:`TransportConfig`, its flags and its
``zenoh.Config``). Payloads are plain ``bytes`` (shared/protocol/wire.py); each carries its own
send time (``sample.timestamp`` is no use for one-way delay). Who uses it: docs/ARCHITECTURE.md.
"""
