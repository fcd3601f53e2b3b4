"""The two sides of a teleoperation pair, named once: ``Side.LOCAL`` (the operator's master arm)
and ``Side.REMOTE`` (the slave arm in the world).

A :class:`Side` is a ``str`` (``Side.LOCAL == "local"``): it keys dicts, file names (``local.npz``)
and key expressions as the plain name, and JSON writes it as that name. On the wire a side is one
byte, :attr:`Side.code` (0 local, 1 remote; :mod:`teleop.shared.protocol.wire`).
"""

from __future__ import annotations

from enum import StrEnum


class Side(StrEnum):
    LOCAL = "local"
    REMOTE = "remote"

    def __repr__(self) -> str:  # as the plain name: messages read ('local', 'remote'), not <Side.LOCAL: ...>
        return repr(self.value)

    @property
    def code(self) -> int:
        """The side's byte on the wire: 0 local, 1 remote."""
        return 0 if self is Side.LOCAL else 1

    @property
    def peer(self) -> Side:
        """The other side."""
        return Side.REMOTE if self is Side.LOCAL else Side.LOCAL


SIDES: tuple[Side, ...] = tuple(Side)
"""Both sides, local first (the order of every per-side table and loop)."""
