"""``teleop-router``: a Zenoh router run from zenoh-python (no separate zenohd needed).

Both daemons can then run in client mode and connect to it::

    teleop-router --listen tcp/127.0.0.1:7448
    teleop-local  --mode client --connect tcp/127.0.0.1:7448
    teleop-remote --mode client --connect tcp/127.0.0.1:7448

It prints its Zenoh id and endpoints, then a line ``ready`` (for scripts and tests), runs
until SIGINT or SIGTERM, closes the session and exits with code 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType

from teleop.shared.config import ConfigError
from teleop.shared.runtime.cli import command_parser
from teleop.shared.runtime.transport.settings import (
    TransportConfig,
    add_transport_args,
    build_zenoh_config,
    transport_config_from_args,
)
from teleop.shared.runtime.transport.zenoh_transport import Transport, configured_endpoints

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7448"


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "teleop-router",
        f"A Zenoh router run from zenoh-python (no separate zenohd needed), listening on "
        f"{DEFAULT_ROUTER_ENDPOINT} unless --listen or --config says else; both daemons then run in client mode "
        "and connect to it (teleop-local --mode client --connect tcp/127.0.0.1:7448, the same for teleop-remote). "
        "Prints its id and endpoints, then 'ready'; runs until SIGINT or SIGTERM.",
        [
            "teleop-router --listen tcp/127.0.0.1:7448",
            "teleop-router --config out/pki/router.json   # teleop-certs --router",
        ],
    )
    add_transport_args(parser, listen=DEFAULT_ROUTER_ENDPOINT)
    return parser


def router_config(args: argparse.Namespace) -> TransportConfig:
    """Router mode; listen on DEFAULT_ROUTER_ENDPOINT unless --listen or --config says else."""
    if args.mode not in (None, "router"):
        raise ConfigError("transport.mode", "teleop-router always runs in router mode")
    listen = () if args.config else (DEFAULT_ROUTER_ENDPOINT,)
    base = TransportConfig(mode="router", listen=listen)
    cfg = transport_config_from_args(args, None, base=base)
    return cfg


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = router_config(args)
        endpoints = configured_endpoints(build_zenoh_config(cfg), "listen", "router")
    except ConfigError as exc:
        print(f"teleop-router: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    transport = Transport(cfg)
    try:
        transport.open()
    except Exception as exc:  # zenoh.ZError: e.g. address already in use
        print(f"teleop-router: cannot start: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"zid {transport.zid}", flush=True)
        for ep in endpoints:
            print(f"listening {ep}", flush=True)
        for ep in cfg.connect:
            print(f"connecting {ep}", flush=True)
        print("ready", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        transport.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print("router stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
