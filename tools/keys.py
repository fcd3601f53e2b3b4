"""``teleop-keys FILE``: a fresh pair key (32 random bytes as hex, mode 0600) for the two stations of
one pair, each started with ``--key-file FILE`` (docs/SECURITY.md)."""

from __future__ import annotations

import argparse

from teleop.shared.runtime.cli import command_parser, run_command, wants_debug


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "teleop-keys",
        "A fresh pair key for the two stations of one pair: 32 random bytes as one line of hexadecimal "
        "digits, mode 0600. Copy it to both hosts and start each daemon with --key-file FILE.",
        "teleop-keys lab1.key",
    )
    p.add_argument("file", help="where to write the key (mode 0600)")
    p.add_argument(
        "--force", action="store_true", help="replace an existing file (both stations then need the new key)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        from teleop.shared.runtime.keys import write_key_file

        path = write_key_file(args.file, force=args.force)
        print(f"teleop-keys: wrote a pair key to {path} (mode 0600); start both daemons with --key-file {path}")
        return 0

    return run_command("teleop-keys", body, debug=wants_debug(argv))


if __name__ == "__main__":
    raise SystemExit(main())
