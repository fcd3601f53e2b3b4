"""Pair keys: the secret both stations of a pair share, read from a file only its owner can read.

A key file holds one line of 64 hexadecimal digits (32 random bytes), mode 0600, written by
``teleop-keys FILE``, ``teleop-certs DIR PAIR`` (``DIR/teleop-PAIR.pairkey``) or, per run,
``teleop-demo``. A daemon reads it with ``--key-file FILE`` (never the key on a command line, where
``ps`` shows it; ``--tls-dir DIR`` implies ``DIR/teleop-SESSION.pairkey`` when it exists), or runs
unauthenticated only with an explicit ``--insecure``. See docs/SECURITY.md.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

from teleop.shared.protocol.wire import KEY_SIZE, Authenticator, insecure, new_key
from teleop.shared.runtime.cli import UsageError, fail_line


class KeyFileError(UsageError):
    """A key file that cannot be used: one line naming the file, the reason and the fix."""


def pair_key_name(pair: str) -> str:
    """The file name ``teleop-certs`` gives a pair's key: ``teleop-PAIR.pairkey``."""
    return f"teleop-{pair}.pairkey"


def write_key_file(path: str | os.PathLike[str], key: bytes | None = None, *, force: bool = False) -> Path:
    """Write ``key`` (a fresh one by default) to ``path`` with mode 0600, atomically.

    Raises :class:`KeyFileError` if the file exists and ``force`` is not set.
    """
    p = Path(path)
    if p.exists() and not force:
        raise KeyFileError(f"{p} exists; pass --force to replace it (both stations then need the new one)")
    key = new_key() if key is None else key
    if len(key) != KEY_SIZE:
        raise ValueError(f"a pair key is {KEY_SIZE} bytes")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, (key.hex() + "\n").encode())
    finally:
        os.close(fd)
    os.replace(tmp, p)
    return p


def read_key_file(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in ``path``; :class:`KeyFileError` unless it is the owner's alone."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise KeyFileError(f"key file {p} not found (make one with: teleop-keys {p})") from None
    except OSError as exc:
        raise KeyFileError(f"key file {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {p} is not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"key file {p} is open to others (mode {mode:04o}): make it owner-only with chmod 600 {p}")
    if st.st_uid != os.geteuid():
        raise KeyFileError(f"key file {p} belongs to uid {st.st_uid}, not to this user (uid {os.geteuid()})")
    try:
        text = p.read_text(encoding="ascii", errors="strict").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"key file {p}: cannot read it ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_SIZE:
        raise KeyFileError(
            f"key file {p}: expected {2 * KEY_SIZE} hexadecimal digits on one line (teleop-keys writes one)"
        )
    return key


def add_key_args(group: Any) -> None:
    """``--key-file`` and ``--insecure`` on a daemon's parser (an argparse group)."""
    group.add_argument(
        "--key-file",
        metavar="FILE",
        help="the pair's key (mode 0600; teleop-keys or teleop-certs writes one, teleop-demo one per run); "
        "every message is authenticated with it. Default with --tls-dir: DIR/teleop-SESSION.pairkey",
    )
    group.add_argument("--insecure", action="store_true",
                       help="run without a pair key: messages are not authenticated (anyone on the network can move the arm)")  # fmt: skip


def auth_from_args(args: Any, session: str, *, prog: str) -> Authenticator:
    """The daemon's authenticator from ``--key-file`` / ``--tls-dir`` / ``--insecure``: :class:`KeyFileError`
    (exit 2) for a bad key file, both flags or neither; one warning line for ``--insecure``."""
    key_file = getattr(args, "key_file", None)
    if key_file is not None and getattr(args, "insecure", False):
        raise KeyFileError("--key-file and --insecure exclude each other")
    if key_file is None and getattr(args, "tls_dir", None):
        candidate = Path(args.tls_dir) / pair_key_name(session)
        if candidate.exists():
            key_file = str(candidate)
    if key_file is not None:
        return Authenticator(read_key_file(key_file), session)
    if getattr(args, "insecure", False):
        fail_line(prog, "WARNING: --insecure: messages are not authenticated; anyone who can reach this Zenoh "
                        "network can forge states and move the arm (use --key-file)")  # fmt: skip
        return insecure(session)
    raise KeyFileError("no pair key: pass --key-file FILE (teleop-keys FILE writes one; teleop-demo makes one per run), "
                       "or --insecure to run unauthenticated")  # fmt: skip
