"""``teleop-router``: a Zenoh router run from zenoh-python (no separate zenohd needed); see its --help.

Prints its Zenoh id and endpoints, then ``ready``; runs until SIGINT or SIGTERM, then exits 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence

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
    return transport_config_from_args(args, None, base=TransportConfig(mode="router", listen=listen))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = router_config(args)
        endpoints = configured_endpoints(build_zenoh_config(cfg), "listen", "router")
    except ConfigError as exc:
        print(f"teleop-router: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    transport = Transport(cfg)
    try:
        transport.open()
    except Exception as exc:  # zenoh.ZError: e.g. address already in use
        print(f"teleop-router: cannot start: {exc}", file=sys.stderr)
        return 1
    try:
        lines = [f"zid {transport.zid}", *(f"listening {ep}" for ep in endpoints)]
        print("\n".join([*lines, *(f"connecting {ep}" for ep in cfg.connect), "ready"]), flush=True)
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
