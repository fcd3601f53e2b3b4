"""``--ros2 DOMAIN``: a station's live state on ROS 2, over rmw_zenoh's keys (docs/ROS2.md).

:class:`Ros2Sink` is a telemetry sink (``append(row)``, ``append_stats``, ``close()``, ``problems``,
``stats()``, as :mod:`teleop.shared.runtime.telemetry`'s): the daemon hands it each trace row, and its
own thread publishes the latest row at ``--ros2-rate`` on a **second Zenoh session**, a client of the
ROS side's router (``rmw_zenohd``, or a ``teleop-router``), never the pair's session: the pair's keys,
TLS and access rules stay on the pair's session and nothing of the ROS side reaches it.
:class:`FanoutSink` lets the daemon keep its rerun sink beside it (:func:`with_ros2`).

Per station, under the namespace ``/teleop/<session>`` (so two pairs never share a topic; the same
topics and types as ``teleop-export``'s MCAP): ``<side>/joint_states`` (sensor_msgs/msg/JointState:
q, q', tau), ``<side>/peer_delayed/joint_states`` (JointState, positions: the peer's delayed view the
station acts on), ``<side>/coordination_error`` (std_msgs/msg/Float64MultiArray), ``<side>/mode``
(std_msgs/msg/String) and, on the remote, ``remote/contact_force`` (geometry_msgs/msg/WrenchStamped).
Header stamps are scenario time on the epoch 1970-01-01 (as in the MCAP export, so a live echo and
the recording line up); each sample's attachment carries the wall-clock publish time (ns), as rmw_zenoh's.

Threads and who owns what:

* **tick thread**: only calls :meth:`Ros2Sink.append`, which stores the row's reference in
  ``_latest`` (one attribute store, ~50 ns: it never waits on this module);
* **publisher thread** (``ros2-<side>``): opens the ROS session (retrying every second until the
  router answers), owns it, its publishers, liveliness tokens, sequence numbers, the encoding
  templates and the counters; it reads ``_latest`` (one reference to an immutable tuple);
* **main thread** (the daemon's supervisor): ``close`` stops and joins the publisher thread, then
  owns and closes what it left; ``stats`` reads the counters (ints, after close for final figures).
"""

from __future__ import annotations

import argparse
import contextlib
import re
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError
from teleop.shared.core.ros2_operator import MAX_CDR_BYTES
from teleop.shared.core.trace import Schema
from teleop.shared.histogram import Histogram, percentiles
from teleop.shared.ros2 import rmw
from teleop.shared.runtime.cli import UsageError, float_flag, int_flag
from teleop.shared.runtime.receivers import OPERATOR_RING
from teleop.shared.runtime.transport.interface import ArrivalRing
from teleop.shared.runtime.transport.settings import TransportConfig, build_zenoh_config, validate_endpoint

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"  # rmw_zenohd's default listener, which the pair's default is too
DEFAULT_RATE_HZ = 100.0
RETRY_S = 1.0  # between attempts to reach the router
QOS = rmw.SENSOR_DATA  # best effort, keep last 5: what a ROS sensor stream offers


@dataclass(frozen=True)
class Ros2Settings:
    """Where and how fast a station publishes on ROS 2: ``domain`` (ROS_DOMAIN_ID, 0-232), ``router``
    (the Zenoh endpoint of the ROS side's router, reached in client mode), ``rate_hz`` (Hz)."""

    domain: int
    router: str = DEFAULT_ROUTER
    rate_hz: float = DEFAULT_RATE_HZ
    tls_dir: str | None = None  # --ros2-tls-dir: mutual TLS to the router (what --operator ros2 needs)
    tls: tuple[str, str, str] | None = None  # (CA, certificate, key) PEM files in tls_dir for this station


def add_ros2_args(parser: argparse.ArgumentParser) -> None:
    """``--ros2 DOMAIN``, ``--ros2-router ENDPOINT``, ``--ros2-rate HZ`` (the daemons, teleop-demo)."""
    g = parser.add_argument_group("ROS 2 (rmw_zenoh; docs/ROS2.md)")
    g.add_argument("--ros2", metavar="DOMAIN", help="publish the station's state on ROS 2 domain DOMAIN (0-232) "
                   "through rmw_zenoh's router, on a second Zenoh session of its own (default: off)")  # fmt: skip
    g.add_argument("--ros2-router", metavar="ENDPOINT", help=f"the ROS side's Zenoh router (rmw_zenohd), reached in "
                   f"client mode; must not be the pair's own endpoint (default {DEFAULT_ROUTER})")  # fmt: skip
    g.add_argument("--ros2-rate", metavar="HZ", help=f"messages a second per topic, at most the tick rate (default "
                   f"{DEFAULT_RATE_HZ:g})")  # fmt: skip
    g.add_argument("--ros2-tls-dir", metavar="DIR", help="mutual TLS to the ROS router (a tls/ --ros2-router): "
                   "DIR/ca.pem and this station's teleop-<session>-<side>.pem/.key (teleop-certs); the local "
                   "station's set-points from ROS 2 need it (default: no TLS)")  # fmt: skip


_HOSTPORT = re.compile(r"^(?P<proto>[a-z0-9-]+)/(?P<host>\[[^\]]+\]|[^:/]+):(?P<port>\d+)")
_LOOPBACK = {"127.0.0.1", "localhost", "[::1]", "::1"}
_WILDCARD = {"0.0.0.0", "[::]", "::"}


def _host_port(endpoint: str) -> tuple[str, str, int] | None:
    m = _HOSTPORT.match(endpoint)
    if m is None:
        return None
    host = m.group("host").lower()
    return (
        m.group("proto"),
        ("127.0.0.1" if host in _LOOPBACK or host.startswith("127.") else host),
        int(m.group("port")),
    )


def router_conflict(router: str, *, listen: Sequence[str], connect: Sequence[str]) -> str | None:
    """Why ``router`` is the pair's own endpoint (a listener of this station, on the same port of the same
    or a wildcard address; or the peer this station connects to), else None."""
    ours = _host_port(router)
    if ours is None:
        return None
    proto, host, port = ours
    for ep in listen:
        theirs = _host_port(ep)
        if theirs and theirs[2] == port and (theirs[1] == host or theirs[1] in _WILDCARD or host in _WILDCARD):
            return f"this station listens there for its peer (--listen {ep})"
    for ep in connect:
        theirs = _host_port(ep)
        if theirs and theirs[1:] == (host, port):
            return f"this station reaches its peer there (--connect {ep})"
    return None


def ros2_settings_from_args(args: argparse.Namespace, tick_hz: float, pair: TransportConfig | None,
                            side: str | None = None) -> Ros2Settings | None:  # fmt: skip
    """The ``--ros2*`` flags checked (one-line :class:`UsageError` each), None without ``--ros2``;
    ``pair``: the pair's transport, whose endpoints the router must not be; with ``side`` too, the
    ``--ros2-tls-dir`` files of that station are looked up."""
    given = [f for f in ("ros2_router", "ros2_rate", "ros2_tls_dir") if getattr(args, f, None) is not None]
    if getattr(args, "ros2", None) is None:
        if given:
            raise UsageError(f"--{given[0].replace('_', '-')} needs --ros2 DOMAIN")
        return None
    domain = int_flag(args.ros2, "--ros2", low=0, high=rmw.DOMAIN_MAX)
    router = args.ros2_router if args.ros2_router is not None else DEFAULT_ROUTER
    try:
        validate_endpoint(router, field_name="--ros2-router", listen=False)
    except ConfigError as exc:
        raise UsageError(f"--ros2-router {exc.reason}") from None
    rate = (
        DEFAULT_RATE_HZ if args.ros2_rate is None else float_flag(args.ros2_rate, "--ros2-rate", low=0.0, low_open=True)
    )
    if rate > tick_hz * (1 + 1e-9):
        raise UsageError(f"--ros2-rate must be at most the tick rate ({tick_hz:g} Hz), got {rate:g}")
    if pair is not None and (why := router_conflict(router, listen=pair.listen, connect=pair.connect)):
        raise UsageError(f"--ros2-router {router} is the pair's own endpoint: {why}; the ROS side needs its own "
                         "router (move the pair to another port, e.g. --listen/--connect tcp/127.0.0.1:7450, or "
                         "rmw_zenohd to another, and say it with --ros2-router)")  # fmt: skip
    tls_dir = getattr(args, "ros2_tls_dir", None)
    tls = None
    if tls_dir is not None:
        if not router.startswith(("tls/", "quic/")):
            raise UsageError(f"--ros2-tls-dir needs a tls/ (or quic/) --ros2-router, got {router} (a tcp/ link would "
                             "not use the certificates)")  # fmt: skip
        tls = ros2_tls_files(tls_dir, pair.session, side) if pair is not None and side is not None else None
    return Ros2Settings(domain, router, rate, tls_dir, tls)


def ros2_tls_files(tls_dir: str, session: str, side: str) -> tuple[str, str, str]:
    """(CA, certificate, key) of ``side`` in ``tls_dir`` (``teleop-certs DIR SESSION``'s names); one line if missing."""
    from teleop.shared.runtime.security import pair_common_name

    d, own = Path(tls_dir), pair_common_name(session, side)
    files = (d / "ca.pem", d / f"{own}.pem", d / f"{own}.key")
    for f in files:
        if not f.is_file():
            raise UsageError(f"--ros2-tls-dir: {f} not found (make it with: teleop-certs {d} {session})")
    return str(files[0]), str(files[1]), str(files[2])


def ros2_flags(settings: Ros2Settings | None) -> list[str]:
    """``settings`` as the daemons' flags (teleop-demo passes them on)."""
    if settings is None:
        return []
    tls = [] if settings.tls_dir is None else ["--ros2-tls-dir", settings.tls_dir]
    flags = ["--ros2", str(settings.domain), "--ros2-router", settings.router, "--ros2-rate", repr(settings.rate_hz)]
    return flags + tls


def ros_session_config(settings: Ros2Settings) -> Any:
    """The ROS session's ``zenoh.Config``: client of ``settings.router``, no scouting, nothing of the pair's;
    with ``settings.tls``, mutual TLS (its CA checks the router, its certificate is this station's)."""
    ca, cert, key = settings.tls or (None, None, None)
    config = build_zenoh_config(TransportConfig(mode="client", connect=(settings.router,), session="ros2",
                                                root_ca=ca, cert=cert, key=key, enable_mtls=settings.tls is not None))  # fmt: skip
    config.insert_json5("connect/timeout_ms", "1000")  # one attempt; the thread retries every RETRY_S
    return config


# -- the station's topics -------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicPlan:
    """One topic: its fully qualified name, type, encoding template and which row columns fill it."""

    name: str
    typename: str
    template: Any  # teleop.shared.ros2.messages.Template (None: the mode, pre-encoded Strings)
    columns: tuple[int, ...]  # row index of each number, in the template's order


def station_plans(side: str, schema: Schema, namespace: str) -> tuple[list[TopicPlan], int]:
    """The station's topics (``namespace``/``side``/...) and the row index of its mode."""
    from teleop.shared.ros2 import messages as m

    at: dict[str, tuple[int, int]] = {}
    col = 0
    for name, width in schema:
        at[name] = (col, width)
        col += width

    def cols(*names: str) -> tuple[int, ...]:
        return tuple(i for n in names for i in range(at[n][0], at[n][0] + at[n][1]))

    s, p = m.LETTER[side], m.LETTER[m.PEER[side]]
    joints = at[f"q_{s}"][1]
    names = [f"{side}_joint_{j + 1}" for j in range(joints)]
    peer_names = [f"{m.PEER[side]}_joint_{j + 1}" for j in range(joints)]
    base = f"{namespace}/{side}"
    spec: list[tuple[str, str, m.Make, tuple[int, ...], bool]] = [
        (f"{base}/joint_states", m.JOINT_STATE, m.joint_state(names), cols(f"q_{s}", f"dq_{s}", f"tau_{s}"), True),
        (f"{base}/peer_delayed/joint_states", m.JOINT_STATE, m.joint_state(peer_names, with_rates=False),
         cols(f"q_{p}_seen"), True),
        (f"{base}/coordination_error", m.FLOAT_ARRAY, m.float_array("joint", joints), cols(f"e_{s}"), False),
    ]  # fmt: skip
    if "f_contact" in at:
        spec.append((f"{base}/contact_force", m.WRENCH, m.wrench(), cols("f_contact"), True))
    plans = [TopicPlan(name, typename, m.Template.build(typename, make, len(c), stamped=stamped), c)
             for name, typename, make, c, stamped in spec]  # fmt: skip
    plans.append(TopicPlan(f"{base}/mode", m.STRING, None, ()))
    return plans, at[f"mode_{s}"][0]


def stamp_of(t: float) -> tuple[int, int] | None:
    """Scenario time ``t`` (s) as a builtin_interfaces/Time (sec, nanosec); None before 0 or not finite."""
    if not t >= 0.0 or t > 2.0**31 - 1:
        return None
    sec, nsec = divmod(int(round(t * 1e9)), 1_000_000_000)
    return sec, nsec


# -- the operator's subscriptions --------------------------------------------------------------------


class OperatorFeed:
    """A :class:`~teleop.shared.runtime.transport.interface.Subscriber` the operator receiver
    (:class:`~teleop.shared.runtime.receivers.OperatorInbox`) reads ROS 2 set-points from: the
    :class:`Ros2Sink`'s subscriptions on the ROS session push each sample into ``ring`` (on Zenoh's
    RX threads, framed: :func:`teleop.shared.ros2.rmw.frame_sample`). Only :meth:`close` ends it:
    a router gone, or not there yet, is an operator gone stale, not a transport lost."""

    def __init__(self, key: str, capacity: int = OPERATOR_RING) -> None:
        self.key = key
        self.ring = ArrivalRing(key, capacity)
        self.oversized = 0  # samples beyond the gate's size cap, dropped uncopied (only Zenoh's RX threads write it)
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        self._closed = True
        self.ring.close()


# -- the sink ---------------------------------------------------------------------------------------


class Ros2Sink:
    """A station's ROS 2 publisher, as a telemetry sink (see the module doc for the threads)."""

    def __init__(self, side: str, session: str, schema: Schema, settings: Ros2Settings, *,
                 warn: Callable[[str], None] | None = None, operator: OperatorFeed | None = None) -> None:  # fmt: skip
        from teleop.shared.core.ros2_operator import OPERATOR_TOPICS
        from teleop.shared.ros2 import messages as m

        self.side = side
        self.settings = settings
        self.namespace = f"/teleop/{m.ros_name(session)}"
        self.node = f"{side}_station"
        self.plans, self._mode_at = station_plans(side, schema, self.namespace)
        self._hashes = {p.typename: m.type_hash(p.typename) for p in self.plans}
        self._modes = {float(i): m.string_message(name) for i, name in enumerate(m.MODE_NAMES)}
        self._unknown_mode = m.string_message
        self.keys = [rmw.topic_keyexpr(settings.domain, p.name, p.typename, self._hashes[p.typename])
                     for p in self.plans]  # fmt: skip
        self.operator = operator  # with it, the operator's set-point topics are subscribed to (--operator ros2)
        self.operator_topics = [] if operator is None else [
            (kind, f"{self.namespace}/{name}", typename, m.type_hash(typename)) for kind, name, typename in OPERATOR_TOPICS
        ]  # fmt: skip
        self.operator_keys = [rmw.topic_keyexpr(settings.domain, name, typename, h)
                              for _, name, typename, h in self.operator_topics]  # fmt: skip
        self._warn = warn or (lambda line: print(line, file=sys.stderr, flush=True))
        self.problems: list[str] = []
        self._latest: tuple[float, ...] | None = None  # the tick's, one reference
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"ros2-{side}", daemon=True)
        # the publisher thread's (the main thread's after close)
        self._session: Any = None
        self._publishers: list[Any] = []
        self._subscribers: list[Any] = []
        self._tokens: list[Any] = []
        self.tokens: list[str] = []
        self.zid = ""
        self.connected_after_s: float | None = None
        self.attempts = 0
        self.rows_published = 0
        self.messages = 0
        self.put_errors = 0
        self.rows_skipped = 0  # rows not yet replaced by a newer one when the next period came
        self.cycle_us = Histogram()  # encode + put of one row's messages (us)
        self._sequence = [0] * len(self.plans)
        self._gids: list[bytes] = []

    def start(self) -> Ros2Sink:
        self._thread.start()
        return self

    # the tick thread's one call -----------------------------------------------------------
    def append(self, row: tuple[float, ...]) -> None:
        """Keep ``row`` (a reference, no copy): the publisher thread takes the latest each period."""
        self._latest = row

    def append_stats(self, t: float, stats: Mapping[str, Any]) -> None:
        """Telemetry's figures: not published on ROS 2."""

    # publisher thread ---------------------------------------------------------------------
    def _open(self) -> bool:
        """Open the ROS session, declare the node's and publishers' tokens and the publishers."""
        import zenoh
        from teleop.shared.runtime.transport.zenoh_transport import _open_session

        self.attempts += 1
        try:
            session = _open_session(ros_session_config(self.settings))
        except zenoh.ZError as exc:
            if self.attempts == 1:
                self._warn(f"teleop-{self.side}: ros2: no router at {self.settings.router} yet ({str(exc).split('!')[0]}); "
                           f"retrying every {RETRY_S:g} s, the station runs on")  # fmt: skip
            return False
        self._session = session
        self.zid = str(session.info.zid())
        d, ns = self.settings.domain, self.namespace
        node = rmw.node_token(d, self.zid, 0, ns, self.node)
        self.tokens = [node]
        self._tokens.append(session.liveliness().declare_token(node))
        for i, (plan, key) in enumerate(zip(self.plans, self.keys, strict=True)):
            token = rmw.publisher_token(d, self.zid, 0, i + 1, ns, self.node, plan.name, plan.typename,
                                        self._hashes[plan.typename], QOS)  # fmt: skip
            self.tokens.append(token)
            self._gids.append(rmw.gid_for(token))
            self._publishers.append(session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA,
                reliability=zenoh.Reliability.BEST_EFFORT))  # fmt: skip
            self._tokens.append(session.liveliness().declare_token(token))
        if self.operator is not None:
            self._subscribe(session, len(self.plans) + 1)
        return True

    def _subscribe(self, session: Any, first_entity: int) -> None:
        """The operator's set-point subscriptions (and their tokens): each sample framed into the feed's ring."""
        assert self.operator is not None
        feed = self.operator
        push = feed.ring.push
        cap = MAX_CDR_BYTES + 2 + rmw.ATTACHMENT_SIZE  # the gate's own size cap: what is larger is never copied
        topics = zip(self.operator_topics, self.operator_keys, strict=True)
        for i, ((kind, name, typename, h), key) in enumerate(topics):

            def on_sample(sample: Any, kind: int = kind) -> None:  # Zenoh's RX thread: frame and push, never raise
                with contextlib.suppress(Exception):
                    payload = sample.payload
                    if len(payload) > cap:
                        feed.oversized += 1
                        return
                    att = sample.attachment
                    push(rmw.frame_sample(kind, payload.to_bytes(), None if att is None else att.to_bytes()))

            self._subscribers.append(session.declare_subscriber(key, on_sample))
            token = rmw.subscription_token(self.settings.domain, self.zid, 0, first_entity + i, self.namespace,
                                           self.node, name, typename, h, QOS)  # fmt: skip
            self.tokens.append(token)
            self._tokens.append(session.liveliness().declare_token(token))

    def _publish(self, row: tuple[float, ...]) -> None:
        """Encode and put one row's messages (each with its attachment)."""
        import zenoh

        stamp = stamp_of(row[0])
        if stamp is None:
            return
        start = time.perf_counter()
        now_ns = time.time_ns()
        for i, plan in enumerate(self.plans):
            if plan.template is None:
                code = row[self._mode_at]
                payload = self._modes.get(code) or self._unknown_mode(f"UNKNOWN({code:g})")
            else:
                payload = plan.template.patch(stamp, [row[c] for c in plan.columns])
            self._sequence[i] += 1
            try:
                self._publishers[i].put(payload, attachment=rmw.attachment(self._sequence[i], now_ns, self._gids[i]))
                self.messages += 1
            except zenoh.ZError:
                self.put_errors += 1
        self.rows_published += 1
        self.cycle_us.add((time.perf_counter() - start) * 1e6)

    def _run(self) -> None:
        opened_at = time.perf_counter()
        try:
            while not self._open():
                if self._stop.wait(RETRY_S):
                    return
            self.connected_after_s = time.perf_counter() - opened_at
            period = 1.0 / self.settings.rate_hz
            last: tuple[float, ...] | None = None
            due = time.perf_counter()
            while not self._stop.wait(max(0.0, due - time.perf_counter())):
                now = time.perf_counter()
                due = due + period if due + period > now else now + period
                row = self._latest
                if row is None or row is last:
                    continue
                last = row
                self._publish(row)
        except Exception as exc:  # never the daemon's end: said at the end (exit 1)
            self.problems.append(f"ros2 publisher stopped: {type(exc).__name__}: {exc}")

    # main thread -------------------------------------------------------------------------
    def close(self) -> None:
        """Stop and join the publisher thread, then undeclare and close what it opened (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                self.problems.append("ros2 publisher thread did not stop within 5 s")
                return
        for handle in (*self._tokens, *self._subscribers, *self._publishers):
            try:
                handle.undeclare()
            except Exception:
                pass
        self._tokens, self._subscribers, self._publishers = [], [], []
        if self._session is not None:
            try:
                self._session.close()
            except Exception:
                pass
            self._session = None
        if self.connected_after_s is None and not self.problems and self.attempts:
            self.problems.append(f"ros2: never reached the router at {self.settings.router} "
                                 f"({self.attempts} attempt{'s' if self.attempts > 1 else ''}): nothing published")  # fmt: skip

    def stats(self) -> dict[str, Any]:
        """What was published (final after close)."""
        return {
            "domain": self.settings.domain,
            "router": self.settings.router,
            "rate_hz": self.settings.rate_hz,
            "zid": self.zid,
            "connected_after_s": self.connected_after_s,
            "attempts": self.attempts,
            "rows_published": self.rows_published,
            "messages": self.messages,
            "put_errors": self.put_errors,
            "cycle_us": percentiles(self.cycle_us),
            "topics": {p.name: k for p, k in zip(self.plans, self.keys, strict=True)},
            "subscribed": {t[1]: k for t, k in zip(self.operator_topics, self.operator_keys, strict=True)},
            "mtls": self.settings.tls is not None,
        }


class FanoutSink:
    """Several telemetry sinks as one: each call goes to each (the tick pays one loop of ``append``s)."""

    def __init__(self, *sinks: Any) -> None:
        self.sinks = sinks

    def append(self, row: tuple[float, ...]) -> None:
        for sink in self.sinks:
            sink.append(row)  # looked up each time: a sink may swap its append (BufferedSink on close)

    def append_stats(self, t: float, stats: Mapping[str, Any]) -> None:
        for sink in self.sinks:
            sink.append_stats(t, stats)

    def close(self) -> None:
        errors = []
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:
                errors.append(exc)
        if errors:
            raise errors[0]

    @property
    def problems(self) -> list[str]:
        return [line for sink in self.sinks for line in getattr(sink, "problems", ())]

    def stats(self) -> dict[str, Any]:
        """The first sink's stats, with each Ros2Sink's under ``ros2``."""
        out: dict[str, Any] = {}
        for sink in self.sinks:
            figures = sink.stats() if callable(getattr(sink, "stats", None)) else None
            if isinstance(sink, Ros2Sink):
                out["ros2"] = figures
            elif figures:
                out = dict(figures) | out
        return out


def with_ros2(telemetry: Any, ros: Ros2Sink | None) -> Any:
    """The daemon's sink: ``telemetry`` and ``ros`` together (either may be None)."""
    if ros is None:
        return telemetry
    return FanoutSink(ros) if telemetry is None else FanoutSink(telemetry, ros)
