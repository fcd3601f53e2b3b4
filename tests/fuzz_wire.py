"""Coverage-guided fuzz target for :func:`shared.wire.decode` (atheris / libFuzzer).

Not collected by pytest (the name does not start with ``test_``). Run with::

    pip install atheris
    python tests/fuzz_wire.py -atheris_runs=1000000      # or any libFuzzer flags

The only exception decode may raise is :class:`shared.wire.DecodeError`; anything else (and
a successful decode that does not re-encode to the same bytes) is a crash.
"""

from __future__ import annotations

import os
import sys

import atheris

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

with atheris.instrument_imports():
    from shared.wire import ClockMsg, DecodeError, decode, encode_clock, encode_state


def test_one_input(data: bytes) -> None:
    """Decode ``data``; DecodeError is the expected outcome for almost all inputs."""
    try:
        msg = decode(data)
    except DecodeError:
        return
    again = encode_clock(msg) if isinstance(msg, ClockMsg) else encode_state(msg)
    if again != data:
        raise AssertionError(f"decoded {msg!r} re-encodes differently")


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
