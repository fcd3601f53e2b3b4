"""``teleop-status``: every station on a Zenoh network, found by liveliness, with its status.

Watches ``teleop/<session>/<side>/alive`` and ``.../status`` (:mod:`teleop.shared.runtime.status`) for
``--wait`` s and prints a row per station; how it joins the network, and the exit status: ``--help``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError
from teleop.shared.runtime.cli import (
    EXIT_FAILED,
    EXIT_OK,
    UsageError,
    command_parser,
    float_flag,
    int_flag,
    run_command,
    wants_debug,
)
from teleop.shared.runtime.status import StatusBoard, fleet_table, pair_rows, status_table
from teleop.shared.runtime.transport.interface import liveliness_key, status_key, validate_session
from teleop.shared.runtime.transport.settings import (
    DEFAULT_ENDPOINT,
    TransportConfig,
    add_transport_args,
    transport_config_from_args,
)
from teleop.shared.runtime.transport.zenoh_transport import Transport
from teleop.shared.side import SIDES

PROG = "teleop-status"


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        PROG,
        "Every station on a Zenoh network, found by liveliness, with its status record: one row per station "
        "after --wait seconds. In peer mode it connects to --connect (default tcp/127.0.0.1:7447) and listens "
        "on an ephemeral loopback port, so stations it hears of by gossip connect to it; through a router "
        "(--mode client) it sees every station the router carries.",
        [
            "teleop-status",
            "teleop-status --connect tcp/10.0.0.2:7447 --session lab1 --watch",
            "teleop-status --connect tls/10.0.0.2:7447 --tls-dir certs/ --session lab1 --json",
        ],
        epilog="Exit status: 0 stations found (or --watch ended), 1 none found within --wait, 2 bad usage or "
        "the session could not be opened.",
    )
    p.add_argument("--wait", default="2.5", metavar="S", help="listen this long before printing (s, default 2.5)")
    p.add_argument("--watch", action="store_true", help="refresh the table every --every seconds until Ctrl-C")
    p.add_argument("--every", default="1", metavar="S", help="refresh period with --watch (s, default 1)")
    p.add_argument("--count", metavar="N", help="with --watch: stop after N tables (default: until Ctrl-C)")
    p.add_argument(
        "--json", action="store_true", help="print JSON ({stations: [...], rejected: {...}}) instead of a table"
    )
    p.add_argument("--key-dir", metavar="DIR", help="each session's status key as DIR/SESSION.status.key (teleop-fleet "
                   "writes them in OUT/pairs-N/keys/): a record that fails its session's key, or of a session without "
                   "one, is dropped and counted (default: none)")  # fmt: skip
    p.add_argument("--fleet", action="store_true", help="one line per pair (session), not per station: the pairs "
                   "in trouble first (holding or gone, missed ticks, transport p99 beyond --latency-threshold), each "
                   "with the router its stations go through")  # fmt: skip
    p.add_argument("--latency-threshold", default="2000", metavar="US", help="with --fleet: a transport p99 beyond "
                   "this is trouble (us, default 2000)")  # fmt: skip
    p.add_argument("--stale", default="3", metavar="S", help="a record older than this is marked stale (s, default 3)")
    p.add_argument("--key-file", metavar="FILE", help="the pair's status key (teleop-keys FILE --derive status --from "
                   "PAIRKEY): records that fail it are dropped and counted (default: none, records shown unverified)")  # fmt: skip
    add_watcher_args(
        p,
        "mutual TLS with teleop-status.pem and access rules that take each station's status from its own certificate only",
    )
    return p


def add_watcher_args(p: argparse.ArgumentParser, tls: str) -> None:
    """``--tls-dir`` (``tls``: what it does), ``--debug`` and the transport flags of a process that is no station."""
    p.add_argument("--tls-dir", metavar="DIR", help=f"teleop-certs directory: {tls} (default: no TLS)")
    p.add_argument("--debug", action="store_true", help="show tracebacks with errors")
    add_transport_args(p, connect=DEFAULT_ENDPOINT, listen="tcp/127.0.0.1:0 in peer mode", tls="none, or --tls-dir's")


def watcher_config(args: argparse.Namespace) -> TransportConfig:
    """The transport of a process that is no station: peer mode connecting to :data:`DEFAULT_ENDPOINT` and
    listening on an ephemeral loopback port (gossip brings the stations); client mode connects only."""
    if args.session is not None:
        validate_session(args.session, field_name="--session")
    base = TransportConfig(connect=(DEFAULT_ENDPOINT,), session=args.session or "default")
    cfg = transport_config_from_args(args, None, base=base)
    if cfg.mode == "peer" and args.listen is None and not cfg.config_file:
        proto = cfg.connect[0].split("/", 1)[0] if cfg.connect else "tcp"
        cfg = replace(cfg, listen=(f"{proto}/127.0.0.1:0",))
    return cfg


@contextmanager
def watching(cfg: TransportConfig) -> Iterator[tuple[Transport, threading.Event]]:
    """The opened transport of ``cfg`` and an event SIGINT / SIGTERM set; both undone on the way out."""
    transport = Transport(cfg)
    try:
        transport.open()
    except Exception as exc:  # zenoh.ZError: a bad endpoint, a port in use
        raise UsageError(f"cannot open the Zenoh session: {str(exc).split(' at /')[0]}") from exc
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield transport, stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        transport.close()


def config_from_args(args: argparse.Namespace) -> TransportConfig:
    """:func:`watcher_config`, with ``--tls-dir``: the monitor's certificate and access rules."""
    cfg = watcher_config(args)
    if args.tls_dir:
        if not args.session:
            raise UsageError("--tls-dir needs --session NAME (the access rules name each session's keys exactly)")
        from teleop.shared.runtime.security import MONITOR_COMMON_NAME, monitor_access_control

        d = Path(args.tls_dir)
        for name in ("ca.pem", f"{MONITOR_COMMON_NAME}.pem", f"{MONITOR_COMMON_NAME}.key"):
            if not (d / name).is_file():
                raise ConfigError("tls_dir", f"{d / name} not found (make it with: teleop-certs {d})")
        cfg = replace(cfg, root_ca=str(d / "ca.pem"), cert=str(d / f"{MONITOR_COMMON_NAME}.pem"),
                      key=str(d / f"{MONITOR_COMMON_NAME}.key"), enable_mtls=True,
                      access_control=monitor_access_control(args.session, relay=cfg.mode == "client"))  # fmt: skip
        plain = [e for e in (*cfg.connect, *cfg.listen) if not e.startswith(("tls/", "quic/"))]
        if plain:
            raise UsageError(f"--tls-dir needs tls/ endpoints; plain ones would be denied: {plain}")
    return cfg


class Listener:
    """The Zenoh side: a status subscriber (keys kept) and a liveliness watch, read by polling."""

    def __init__(self, transport: Transport, session: str | None, verify_key: bytes | None = None,
                 session_keys: dict[str, bytes] | None = None) -> None:  # fmt: skip
        import zenoh

        self.board = StatusBoard(status_key=verify_key, session_keys=session_keys)
        self._zenoh = zenoh
        # One session: the exact keys (access rules name exact keys; a wildcard would be denied).
        if session:
            status = [status_key(session, side) for side in SIDES]
            alive = [liveliness_key(session, side) for side in SIDES]
        else:
            status, alive = ["teleop/*/*/status"], ["teleop/*/*/alive"]
        self._subs = [transport.session.declare_subscriber(k, zenoh.handlers.RingChannel(4096)) for k in status]
        self._watches = [transport.watch_liveliness(k) for k in alive]

    def poll(self) -> None:
        now = time.monotonic()
        for sub in self._subs:
            while (sample := sub.try_recv()) is not None:
                if sample.kind == self._zenoh.SampleKind.PUT:
                    self.board.offer(str(sample.key_expr), sample.payload.to_bytes(), now)
        self.board.set_alive(k for w in self._watches for k in w.alive_keys)

    def rows(self, session: str | None, stale_s: float) -> list[dict[str, Any]]:
        self.poll()
        return self.board.rows(time.monotonic(), session=session, stale_s=stale_s)


KEY_SUFFIX = ".status.key"


def read_key_dir(path: str) -> dict[str, bytes]:
    """Each ``SESSION.status.key`` of ``path`` (owner-only, as every key file): {session: key}."""
    from teleop.shared.runtime.keys import read_key_file

    d = Path(path)
    if not d.is_dir():
        raise UsageError(f"--key-dir {path}: not a directory")
    keys = {p.name.removesuffix(KEY_SUFFIX): read_key_file(p) for p in sorted(d.glob(f"*{KEY_SUFFIX}"))}
    if not keys:
        raise UsageError(f"--key-dir {path}: no SESSION{KEY_SUFFIX} file in it")
    return keys


def show(rows: list[dict[str, Any]], board: StatusBoard, *, as_json: bool, clear: bool,
         fleet_threshold_us: float | None = None) -> None:  # fmt: skip
    """Print one table (or JSON); ``fleet_threshold_us`` (not None): the fleet view, one line per pair."""
    if fleet_threshold_us is not None:
        pairs = pair_rows(rows, latency_threshold_us=fleet_threshold_us)
        if as_json:
            print(json.dumps({"pairs": pairs, "rejected": dict(board.rejected), "verified": board.verified},
                             default=str), flush=True)  # fmt: skip
            return
        if clear:
            sys.stdout.write("\x1b[H\x1b[J")
        print(fleet_table(pairs), flush=True)
        print(verification_line(board), flush=True)
        return
    if as_json:
        print(json.dumps({"stations": rows, "rejected": dict(board.rejected), "verified": board.verified}, default=str),
              flush=True)  # fmt: skip
        return
    if clear:
        sys.stdout.write("\x1b[H\x1b[J")
    print(status_table(rows), flush=True)
    print(verification_line(board), flush=True)


def verification_line(board: StatusBoard) -> str:
    """Whether the records shown were checked, and how many failed the status key."""
    if not board.verified:
        return "records unverified (no --key-file: anyone on the network can publish a station's status)"
    failed = board.rejected.get("mac", 0)
    if board.session_keys is not None:
        unknown = board.rejected.get("unknown_session", 0)
        return (f"records verified with each session's status key; {failed} failed it, {unknown} of sessions "
                "without a key (dropped)")  # fmt: skip
    return f"records verified with the status key; {failed} failed it (dropped)"


def run(args: argparse.Namespace) -> int:
    wait = float_flag(args.wait, "--wait", low=0.0, low_open=True, high=600.0)
    every = float_flag(args.every, "--every", low=0.0, low_open=True, high=3600.0)
    stale = float_flag(args.stale, "--stale", low=0.0, low_open=True, high=3600.0)
    count = None if args.count is None else int_flag(args.count, "--count", low=1)
    threshold = float_flag(args.latency_threshold, "--latency-threshold", low=0.0, low_open=True, high=1e7)
    fleet = threshold if args.fleet else None
    cfg = config_from_args(args)
    verify_key = None
    session_keys = None
    if args.key_file is not None and args.key_dir is not None:
        raise UsageError("give --key-file (one pair's status key) or --key-dir (each session's), not both")
    if args.key_file is not None:
        from teleop.shared.runtime.keys import read_key_file

        verify_key = read_key_file(args.key_file)
    if args.key_dir is not None:
        session_keys = read_key_dir(args.key_dir)
    with watching(cfg) as (transport, stop):
        listener = Listener(transport, args.session, verify_key, session_keys)
        deadline = time.monotonic() + wait
        while not stop.is_set() and time.monotonic() < deadline:
            listener.poll()
            stop.wait(0.05)
        rows = listener.rows(args.session, stale)
        if not args.watch:
            show(rows, listener.board, as_json=args.json, clear=False, fleet_threshold_us=fleet)
            if not rows:
                where = ", ".join(cfg.connect) or "the network"
                print(f"{PROG}: no station found via {where} within {wait:g} s"
                      + (f" (session {args.session})" if args.session else ""), file=sys.stderr)  # fmt: skip
                return EXIT_FAILED
            return EXIT_OK
        tty = sys.stdout.isatty()
        shown = 0
        while not stop.is_set():
            show(rows, listener.board, as_json=args.json, clear=tty, fleet_threshold_us=fleet)
            shown += 1
            if count is not None and shown >= count:
                break
            if not tty and not args.json:
                print(flush=True)
            stop.wait(every)
            rows = listener.rows(args.session, stale)
        return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args), debug=wants_debug(argv))


if __name__ == "__main__":
    raise SystemExit(main())
