"""``teleop-keys FILE``: a fresh pair key (32 random bytes as hex, mode 0600) for the two stations of
one pair, each started with ``--key-file FILE``; ``teleop-keys FILE --derive operator|status --from
PAIRKEY`` (or ``--derive status --from-operator OPKEY``): a key derived one way from it, for
``teleop-operator`` (its set-points) or a console (``teleop-status``: the status records and
feedback), which cannot forge what the key before it signs (docs/SECURITY.md)."""

from __future__ import annotations

import argparse

from teleop.shared.runtime.cli import UsageError, command_parser, run_command, wants_debug


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "teleop-keys",
        "A fresh pair key for the two stations of one pair: 32 random bytes as one line of hexadecimal "
        "digits, mode 0600. Copy it to both hosts and start each daemon with --key-file FILE. With --derive, "
        "a key derived one way from it instead: 'operator' for teleop-operator (it signs set-points, it cannot "
        "forge states), 'status' for teleop-status (it checks status records and operator feedback, it cannot "
        "forge set-points or states).",
        [
            "teleop-keys lab1.key",
            "teleop-keys lab1.operator.key --derive operator --from lab1.key",
            "teleop-keys lab1.status.key --derive status --from lab1.key",
        ],
    )
    p.add_argument("file", help="where to write the key (mode 0600)")
    p.add_argument(
        "--force", action="store_true", help="replace an existing file (both stations then need the new key)"
    )
    p.add_argument(
        "--derive",
        choices=("operator", "status"),
        help="write a key derived from --from's (default: none, a fresh pair key)",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--from", dest="from_file", metavar="PAIRKEY", help="with --derive: the pair key file (default: none)"
    )
    src.add_argument(
        "--from-operator", metavar="OPKEY", help="with --derive status: the operator key file (default: none)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        from teleop.shared.protocol.wire import derive_key
        from teleop.shared.runtime.keys import read_key_file, write_key_file

        if args.derive is None:
            if args.from_file or args.from_operator:
                raise UsageError("--from / --from-operator go with --derive operator|status")
            path = write_key_file(args.file, force=args.force)
            print(f"teleop-keys: wrote a pair key to {path} (mode 0600); start both daemons with --key-file {path}")
            return 0
        if args.from_operator is not None:
            if args.derive != "status":
                raise UsageError("--from-operator derives the status key only (--derive status)")
            key = derive_key(read_key_file(args.from_operator), "status")
        elif args.from_file is not None:
            key = derive_key(read_key_file(args.from_file), "operator")
            if args.derive == "status":
                key = derive_key(key, "status")
        else:
            raise UsageError("--derive needs --from PAIRKEY (or --from-operator OPKEY for the status key)")
        path = write_key_file(args.file, key, force=args.force)
        use = "teleop-operator --key-file" if args.derive == "operator" else "teleop-status --key-file"
        print(f"teleop-keys: wrote the {args.derive} key to {path} (mode 0600); give it to {use} {path}")
        return 0

    return run_command("teleop-keys", body, debug=wants_debug(argv))


if __name__ == "__main__":
    raise SystemExit(main())
