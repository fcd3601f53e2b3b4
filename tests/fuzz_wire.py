"""Coverage-guided fuzz target for :func:`teleop.shared.protocol.wire.decode` (atheris / libFuzzer).

Not collected by pytest (the name does not start with ``test_``). Run with::

    pip install atheris
    python tests/fuzz_wire.py -atheris_runs=1000000      # or any libFuzzer flags

Each input is decoded twice under a pair key: as it is (the screen and the MAC path: almost
everything ends at ``length``, ``version`` or ``mac``), and with its last 16 bytes replaced
by the right tag (so the value checks behind the MAC are reached too). The only exception
decode may raise is :class:`teleop.shared.protocol.wire.DecodeError`; anything else (and a successful
decode that does not re-encode to the same bytes) is a crash.
"""

from __future__ import annotations

import os
import sys

import atheris

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

with atheris.instrument_imports():
    from teleop.shared.protocol.wire import (
        Authenticator,
        ClockMsg,
        DecodeError,
        HelloMsg,
        StateMsg,
        decode,
        encode_clock,
        encode_hello,
        encode_state,
        screen,
    )

AUTH = Authenticator(bytes(range(32)), "fuzz")


def _round_trip(data: bytes) -> None:
    verdict = screen(data, AUTH)
    try:
        msg = decode(data, AUTH)
    except DecodeError as exc:
        if verdict is None and exc.reason in ("length", "magic", "version", "kind", "side", "dof", "mac"):
            raise AssertionError(f"screen passed what decode refuses for {exc.reason}") from exc
        return
    if verdict is not None:
        raise AssertionError(f"screen refused ({verdict}) what decode accepts")
    if isinstance(msg, StateMsg):
        again = encode_state(msg, AUTH)
    elif isinstance(msg, ClockMsg):
        again = encode_clock(msg, AUTH)
    else:
        assert isinstance(msg, HelloMsg)
        again = encode_hello(msg, AUTH)
    if again != data:
        raise AssertionError(f"decoded {msg!r} re-encodes differently")


def test_one_input(data: bytes) -> None:
    """The MAC path as received, then the value checks behind a valid tag."""
    _round_trip(data)
    if len(data) > 16:
        _round_trip(data[:-16] + AUTH.tag(data[:-16]))


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
