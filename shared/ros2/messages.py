"""ROS 2 messages for the stations' topics, from rosbags' Jazzy typestore (I/O-free, no threads).

The definitions, the CDR encoding and the RIHS01 type hashes are rosbags' (``Stores.ROS2_JAZZY``),
imported on first use (a station without ``--ros2`` never loads it). Each topic's messages have one
fixed layout, so :class:`Template` encodes one message with marker numbers to find where each number
sits, and later messages are that template with their numbers patched in: :meth:`Template.fill`
(N rows at once, numpy: teleop-export) or :meth:`Template.patch` (one row: the live publisher).
Used by :mod:`teleop.tools.export` (MCAP) and :mod:`teleop.shared.runtime.ros2_publisher` (rmw_zenoh).
"""

from __future__ import annotations

import re
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

DISTRO = "jazzy"
MODE_NAMES = ("WAITING", "RAMPING", "COUPLED", "HOLDING")  # teleop.shared.core.coupling.CouplingMode 0..3
PEER = {"local": "remote", "remote": "local"}
LETTER = {"local": "l", "remote": "r"}
JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH = "geometry_msgs/msg/WrenchStamped"
FLOAT_ARRAY = "std_msgs/msg/Float64MultiArray"
STRING = "std_msgs/msg/String"

_SEC_MARK, _NSEC_MARK = 0x5EC0_7A11, 0x3ADE_68B1  # marker stamp (int32 sec, uint32 nanosec) of a template


def typestore() -> Any:
    """rosbags' ROS 2 Jazzy typestore (message classes, definitions, CDR, RIHS01), made once."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


_TYPESTORE: Any = None


def type_hash(typename: str) -> str:
    """The RIHS01 type hash of ``typename`` in Jazzy (what rmw_zenoh keys and rosbag2 record)."""
    return str(typestore().hash_rihs01(typename))


def msgdef(typename: str) -> str:
    """The ros2msg schema text of ``typename`` (its definition, then each nested one after a ``MSG:`` line)."""
    return str(typestore().generate_msgdef(typename, ros_version=2)[0])


def _marker(i: int) -> float:
    """The i-th marker number of a template: a double whose 8 bytes occur nowhere else in a message."""
    return float(struct.unpack("<d", b"\x5b\x7e" + struct.pack("<H", i) + b"\x3c\x91\x4f\x1d")[0])


Make = Callable[[tuple[int, int] | None, Sequence[float]], Any]
"""Builds a message from a header stamp (sec, nanosec; None: the type has no header) and its numbers."""


@dataclass(frozen=True)
class Template:
    """One topic's CDR message with the byte offset of each patched number (little-endian)."""

    typename: str
    raw: bytes
    stamp: tuple[int, int] | None  # offsets of stamp.sec (int32) and stamp.nanosec (uint32)
    values: tuple[int, ...]  # offset of each float64, in the order make() takes them

    @classmethod
    def build(cls, typename: str, make: Make, count: int, *, stamped: bool) -> Template:
        """Encode ``make`` once with marker numbers and find where each landed (each exactly once)."""
        raw = bytes(typestore().serialize_cdr(make((_SEC_MARK, _NSEC_MARK) if stamped else None,
                                                   [_marker(i) for i in range(count)]), typename))  # fmt: skip

        def where(pattern: bytes) -> int:
            at = raw.find(pattern)
            if at < 0 or raw.find(pattern, at + 1) >= 0:
                raise AssertionError(f"{typename}: a template marker is missing or repeated")
            return at

        stamp = (where(struct.pack("<i", _SEC_MARK)), where(struct.pack("<I", _NSEC_MARK))) if stamped else None
        return cls(typename, raw, stamp, tuple(where(struct.pack("<d", _marker(i))) for i in range(count)))

    def fill(self, sec: np.ndarray, nsec: np.ndarray, values: np.ndarray) -> np.ndarray:
        """(N, len(raw)) bytes: the template with row i's stamp and numbers (``values`` (N, count))."""
        n = len(values)
        block = np.tile(np.frombuffer(self.raw, dtype=np.uint8), (n, 1))
        if self.stamp is not None:
            block[:, self.stamp[0] : self.stamp[0] + 4] = sec.astype("<i4").view(np.uint8).reshape(n, 4)
            block[:, self.stamp[1] : self.stamp[1] + 4] = nsec.astype("<u4").view(np.uint8).reshape(n, 4)
        cols = np.ascontiguousarray(values, dtype="<f8")
        for k, at in enumerate(self.values):
            block[:, at : at + 8] = cols[:, k : k + 1].view(np.uint8)
        return block

    def patch(self, stamp: tuple[int, int] | None, values: Sequence[float]) -> bytes:
        """One message: the template with ``stamp`` (sec, nanosec) and ``values`` (float64 each) patched in."""
        buf = bytearray(self.raw)
        if self.stamp is not None and stamp is not None:
            _I32.pack_into(buf, self.stamp[0], stamp[0])
            _U32.pack_into(buf, self.stamp[1], stamp[1])
        pack = _F64.pack_into
        for at, value in zip(self.values, values, strict=True):
            pack(buf, at, value)
        return bytes(buf)


_I32, _U32, _F64 = struct.Struct("<i"), struct.Struct("<I"), struct.Struct("<d")


def _header(stamp: tuple[int, int] | None, frame_id: str = "") -> Any:
    ts = typestore().types
    sec, nsec = stamp or (0, 0)
    return ts["std_msgs/msg/Header"](stamp=ts["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id)


def joint_state(names: Sequence[str], *, with_rates: bool = True) -> Make:
    """A JointState of ``names``: numbers are positions (then velocities and efforts ``with_rates``)."""
    cls = typestore().types[JOINT_STATE]
    n = len(names)

    def make(stamp: tuple[int, int] | None, v: Sequence[float]) -> Any:
        arr = np.asarray(v, dtype=np.float64)
        empty = np.zeros(0)
        return cls(header=_header(stamp), name=list(names), position=arr[:n],
                   velocity=arr[n : 2 * n] if with_rates else empty, effort=arr[2 * n :] if with_rates else empty)  # fmt: skip

    return make


def wrench(frame_id: str = "world") -> Make:
    """A WrenchStamped whose numbers are the force's x and y (N; z and the torque are 0)."""
    ts = typestore().types
    vec = ts["geometry_msgs/msg/Vector3"]

    def make(stamp: tuple[int, int] | None, v: Sequence[float]) -> Any:
        force = vec(x=float(v[0]), y=float(v[1]), z=0.0)
        return ts[WRENCH](header=_header(stamp, frame_id), wrench=ts["geometry_msgs/msg/Wrench"](force=force, torque=vec(x=0.0, y=0.0, z=0.0)))  # fmt: skip

    return make


def float_array(label: str, n: int) -> Make:
    """A Float64MultiArray of n numbers, one dimension named ``label``."""
    ts = typestore().types
    layout = ts["std_msgs/msg/MultiArrayLayout"](
        dim=[ts["std_msgs/msg/MultiArrayDimension"](label=label, size=n, stride=n)], data_offset=0
    )

    def make(stamp: tuple[int, int] | None, v: Sequence[float]) -> Any:
        return ts[FLOAT_ARRAY](layout=layout, data=np.asarray(v, dtype=np.float64))

    return make


def string_message(text: str) -> bytes:
    """A std_msgs/msg/String as CDR."""
    return bytes(typestore().serialize_cdr(typestore().types[STRING](data=text), STRING))


def ros_name(text: str) -> str:
    """``text`` as one ROS name token: letters, digits and '_' (others become '_'), not starting with a digit."""
    token = re.sub(r"[^A-Za-z0-9_]", "_", text).strip("_") or "run"
    return f"_{token}" if token[0].isdigit() else token
