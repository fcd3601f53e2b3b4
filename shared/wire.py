"""The wire message: a fixed little-endian ``struct`` layout with a CRC-32 trailer.

Layout (all little-endian, no padding)::

    offset size  field
    0      4     magic      b"TLOP"
    4      1     version    u8, = VERSION (1)
    5      1     kind       u8, STATE=1, PING=2, PONG=3
    6      1     side       u8, LOCAL=0, REMOTE=1 (the sender)
    7      1     dof        u8, 1..7 for STATE, 0 for PING/PONG
    8      8     epoch      u64, random per sender process (new_epoch()), nonzero
    16     8     seq        u64, per-epoch sequence number
    STATE (total 44 + 16 * dof bytes):
    24     8     t_sample   f64, sender clock when q/dq were sampled [s]
    32     8     t_release  f64, sender clock when the message left the sender [s]
    40     8*dof q          f64 joint positions [rad]
    ..     8*dof dq         f64 joint velocities [rad/s]
    PING / PONG (total 52 bytes), NTP-style clock sync, 0.0 where not yet known:
    24     8     t0         f64, client send time, client clock [s]
    32     8     t1         f64, server receive time, server clock [s]
    40     8     t2         f64, server send time, server clock [s]
    last   4     crc        u32, zlib.crc32 over every byte before it

Times are on the sender's monotonic clock (e.g. ``time.monotonic()``), not wall-clock time:
they must lie in ``[0, MAX_TIME_S]`` (1e9 s, ~31 years of uptime), which the Unix epoch does
not. The CRC catches corruption, not forgery: authenticity is the transport's job (mTLS and
access control).

:func:`decode` validates everything and raises only :class:`DecodeError` (a ``ValueError``
with a short ``reason`` code) whatever it is given. :func:`encode_state` /
:func:`encode_clock` apply the same checks and raise ``ValueError`` so that whatever is
encoded decodes.
"""

from __future__ import annotations

import math
import secrets
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, NoReturn

MAGIC: Final = b"TLOP"
VERSION: Final = 1

STATE: Final = 1
PING: Final = 2
PONG: Final = 3
KINDS: Final = frozenset((STATE, PING, PONG))

LOCAL: Final = 0
REMOTE: Final = 1
SIDES: Final = frozenset((LOCAL, REMOTE))

MIN_DOF: Final = 1
MAX_DOF: Final = 7
MAX_ABS_Q: Final = 100.0  # rad
MAX_ABS_DQ: Final = 1000.0  # rad/s
MAX_TIME_S: Final = 1e9  # s
U64_MAX: Final = 2**64 - 1

HEADER_SIZE: Final = 24
CRC_SIZE: Final = 4
CLOCK_SIZE: Final = HEADER_SIZE + 3 * 8 + CRC_SIZE  # 52


def state_size(dof: int) -> int:
    """Encoded size of a STATE message with ``dof`` joints [bytes]: 44 + 16 * dof."""
    return HEADER_SIZE + 16 + 16 * dof + CRC_SIZE


# Precompiled layouts. Encoders pack everything but the CRC; decoders unpack the part after
# the 8 fixed header bytes (epoch, seq, floats), the first 8 bytes being read by indexing.
_HEAD: Final = struct.Struct("<4sBBBBQQ")
_CRC: Final = struct.Struct("<I")
_STATE_ENC: Final = {n: struct.Struct(f"<4sBBBBQQ{2 + 2 * n}d") for n in range(1, MAX_DOF + 1)}
_STATE_DEC: Final = {n: struct.Struct(f"<QQ{2 + 2 * n}d") for n in range(1, MAX_DOF + 1)}
_STATE_LEN: Final = {n: state_size(n) for n in range(1, MAX_DOF + 1)}
_CLOCK_ENC: Final = struct.Struct("<4sBBBBQQ3d")
_CLOCK_DEC: Final = struct.Struct("<QQ3d")
# The first 8 bytes of every well-formed STATE message -> its dof (decoder fast path).
_STATE_HEAD: Final = {MAGIC + bytes((VERSION, STATE, side, n)): n for n in _STATE_LEN
                      for side in SIDES}


class DecodeError(ValueError):
    """A received buffer is not a valid message.

    Attributes:
        reason: short machine-readable code, one of ``"type"``, ``"length"``, ``"magic"``,
            ``"version"``, ``"kind"``, ``"side"``, ``"dof"``, ``"crc"``, ``"epoch"``,
            ``"nonfinite"``, ``"magnitude"``, ``"time"``; suitable as a counter key.
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


@dataclass(frozen=True, slots=True)
class StateMsg:
    """One sample of a station's arm state.

    Attributes:
        side: sender, ``LOCAL`` (0) or ``REMOTE`` (1).
        epoch: sender process identity, random nonzero u64 (see :func:`new_epoch`).
        seq: per-epoch sequence number, u64, increasing by one per message sent.
        t_sample: sender's monotonic clock when ``q``/``dq`` were sampled [s].
        t_release: sender's monotonic clock when the message was released [s],
            ``>= t_sample`` (the difference is the emulated egress delay plus queueing).
        q: joint positions, ``dof`` floats [rad], ``|q_i| <= 100``.
        dq: joint velocities, ``dof`` floats [rad/s], ``|dq_i| <= 1000``.
    """

    side: int
    epoch: int
    seq: int
    t_sample: float
    t_release: float
    q: tuple[float, ...]
    dq: tuple[float, ...]

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self.q)


@dataclass(frozen=True, slots=True)
class ClockMsg:
    """A clock-synchronisation probe (NTP-style); see :mod:`shared.clock`.

    The client sends ``PING`` with ``t0`` set (``t1 = t2 = 0``); the server answers ``PONG``
    echoing ``epoch``/``seq``/``t0`` and setting ``t1`` (its receive time) and ``t2`` (its
    send time); the client notes ``t3`` on receipt.

    Attributes:
        kind: ``PING`` (2) or ``PONG`` (3).
        side: sender, ``LOCAL`` or ``REMOTE``.
        epoch: the *client's* epoch (echoed by the server) [u64].
        seq: the client's probe number, echoed [u64].
        t0: client send time, client clock [s].
        t1: server receive time, server clock [s] (0.0 in a PING).
        t2: server send time, server clock [s] (0.0 in a PING).
    """

    kind: int
    side: int
    epoch: int
    seq: int
    t0: float
    t1: float
    t2: float


def new_epoch() -> int:
    """A fresh random nonzero u64 identifying this sender process (a "session")."""
    while True:
        e = secrets.randbits(64)
        if e:
            return e


# -- validation shared by encoders (ValueError) and decoder (DecodeError) --------------------


def _bad_float(values: tuple[float, ...] | list[float], limit: float) -> str | None:
    """Reason code if any value is non-finite or out of ``[-limit, limit]``, else None."""
    for x in values:
        if not -limit <= x <= limit:
            return "nonfinite" if not math.isfinite(x) else "magnitude"
    return None


def _bad_time(t: float) -> str | None:
    if not 0.0 <= t <= MAX_TIME_S:
        return "nonfinite" if not math.isfinite(t) else "time"
    return None


def _state_problem(msg: StateMsg) -> tuple[str, str] | None:
    """(reason, message) if ``msg`` cannot be encoded or is invalid, else None."""
    if msg.side not in SIDES:
        return "side", f"side {msg.side!r} not in {{0, 1}}"
    if not 0 < msg.epoch <= U64_MAX:
        return "epoch", f"epoch {msg.epoch!r} not a nonzero u64"
    if not 0 <= msg.seq <= U64_MAX:
        return "seq", f"seq {msg.seq!r} not a u64"
    dof = len(msg.q)
    if not MIN_DOF <= dof <= MAX_DOF:
        return "dof", f"dof {dof} not in [{MIN_DOF}, {MAX_DOF}]"
    if len(msg.dq) != dof:
        return "dof", f"len(dq) {len(msg.dq)} != len(q) {dof}"
    for name, t in (("t_sample", msg.t_sample), ("t_release", msg.t_release)):
        r = _bad_time(t)
        if r:
            return r, f"{name} {t!r} not finite in [0, {MAX_TIME_S:g}] s"
    if not msg.t_release >= msg.t_sample:
        return "time", f"t_release {msg.t_release!r} < t_sample {msg.t_sample!r}"
    r = _bad_float(msg.q, MAX_ABS_Q)
    if r:
        return r, f"q {msg.q!r} not finite within +-{MAX_ABS_Q:g} rad"
    r = _bad_float(msg.dq, MAX_ABS_DQ)
    if r:
        return r, f"dq {msg.dq!r} not finite within +-{MAX_ABS_DQ:g} rad/s"
    return None


def _clock_problem(msg: ClockMsg) -> tuple[str, str] | None:
    if msg.kind not in (PING, PONG):
        return "kind", f"clock kind {msg.kind!r} not PING (2) or PONG (3)"
    if msg.side not in SIDES:
        return "side", f"side {msg.side!r} not in {{0, 1}}"
    if not 0 < msg.epoch <= U64_MAX:
        return "epoch", f"epoch {msg.epoch!r} not a nonzero u64"
    if not 0 <= msg.seq <= U64_MAX:
        return "seq", f"seq {msg.seq!r} not a u64"
    for name, t in (("t0", msg.t0), ("t1", msg.t1), ("t2", msg.t2)):
        r = _bad_time(t)
        if r:
            return r, f"{name} {t!r} not finite in [0, {MAX_TIME_S:g}] s"
    return None


# -- encoding ---------------------------------------------------------------------------------


def encode_state(msg: StateMsg) -> bytes:
    """Encode a STATE message: ``44 + 16 * dof`` bytes.

    Raises:
        ValueError: a field is out of range (side, epoch, seq, dof, non-finite or too large
            values, times outside ``[0, 1e9]`` s, ``t_release < t_sample``) or of a wrong type.
    """
    try:
        q = msg.q
        dq = msg.dq
        dof = len(q)
        ts = msg.t_sample
        tr = msg.t_release
        # Fast path: everything in range (comparisons are False for NaN); struct checks the
        # integer ranges.
        if (
            0.0 <= ts <= tr <= MAX_TIME_S
            and len(dq) == dof
            and msg.side in SIDES
            and msg.epoch > 0
            and _bad_float(q, MAX_ABS_Q) is None
            and _bad_float(dq, MAX_ABS_DQ) is None
        ):
            s = _STATE_ENC.get(dof)
            if s is not None:
                head = s.pack(MAGIC, VERSION, STATE, msg.side, dof, msg.epoch, msg.seq,
                              ts, tr, *q, *dq)
                return head + _CRC.pack(zlib.crc32(head))
    except (TypeError, AttributeError, struct.error):
        pass
    _raise_problem(_state_problem, msg)


def encode_clock(msg: ClockMsg) -> bytes:
    """Encode a PING or PONG message: 52 bytes.

    Raises:
        ValueError: a field is out of range (kind, side, epoch, seq, times) or of a wrong type.
    """
    try:
        if _clock_problem(msg) is None:
            head = _CLOCK_ENC.pack(MAGIC, VERSION, msg.kind, msg.side, 0, msg.epoch, msg.seq,
                                   msg.t0, msg.t1, msg.t2)
            return head + _CRC.pack(zlib.crc32(head))
    except (TypeError, AttributeError, struct.error):
        pass
    _raise_problem(_clock_problem, msg)


def _raise_problem(check: Callable[[Any], tuple[str, str] | None], msg: Any) -> NoReturn:
    """Raise the ValueError explaining why ``msg`` could not be encoded."""
    try:
        problem = check(msg)
    except (TypeError, AttributeError) as exc:
        raise ValueError(f"cannot encode {msg!r}: {exc}") from None
    if problem is None:
        raise ValueError(f"cannot encode {msg!r}: a field has a wrong type")
    raise ValueError(f"{problem[0]}: {problem[1]}")


# -- decoding ---------------------------------------------------------------------------------

# Build decoded messages without the frozen-dataclass __init__ (which goes through
# object.__setattr__ per field, ~1.2 us for StateMsg): set the slots through their member
# descriptors instead (~0.4 us). The result is an ordinary, equal, frozen instance.
_new = object.__new__
_S_SET = tuple(StateMsg.__dict__[f].__set__ for f in StateMsg.__slots__)
_C_SET = tuple(ClockMsg.__dict__[f].__set__ for f in ClockMsg.__slots__)


def _make_state(side: int, epoch: int, seq: int, ts: float, tr: float,
                q: tuple[float, ...], dq: tuple[float, ...]) -> StateMsg:
    s0, s1, s2, s3, s4, s5, s6 = _S_SET
    m: StateMsg = _new(StateMsg)
    s0(m, side)
    s1(m, epoch)
    s2(m, seq)
    s3(m, ts)
    s4(m, tr)
    s5(m, q)
    s6(m, dq)
    return m


def _make_clock(kind: int, side: int, epoch: int, seq: int,
                t0: float, t1: float, t2: float) -> ClockMsg:
    m: ClockMsg = _new(ClockMsg)
    for setter, value in zip(_C_SET, (kind, side, epoch, seq, t0, t1, t2), strict=True):
        setter(m, value)
    return m


def _as_bytes(data: Any) -> bytes:
    if isinstance(data, bytes | bytearray):
        return bytes(data)
    if isinstance(data, memoryview):
        try:
            return data.tobytes()
        except (TypeError, ValueError) as exc:  # e.g. a released view
            raise DecodeError("type", f"unreadable buffer: {exc}") from None
    raise DecodeError("type", f"expected bytes, got {type(data).__name__}")


def _check_header(data: bytes) -> tuple[int, int, int]:
    """Validate length, magic, version, kind, side, dof and CRC; return (kind, side, dof)."""
    n = len(data)
    if n < HEADER_SIZE + CRC_SIZE:
        raise DecodeError("length", f"{n} bytes, shorter than any message")
    if data[0:4] != MAGIC:
        raise DecodeError("magic", f"magic {bytes(data[0:4])!r} != {MAGIC!r}")
    version = data[4]
    if version != VERSION:
        raise DecodeError("version", f"version {version} != {VERSION}")
    kind = data[5]
    side = data[6]
    dof = data[7]
    if kind not in KINDS:
        raise DecodeError("kind", f"kind {kind} not in {{1, 2, 3}}")
    if side not in SIDES:
        raise DecodeError("side", f"side {side} not in {{0, 1}}")
    if kind == STATE:
        if not MIN_DOF <= dof <= MAX_DOF:
            raise DecodeError("dof", f"dof {dof} not in [{MIN_DOF}, {MAX_DOF}]")
        expected = _STATE_LEN[dof]
    else:
        if dof != 0:
            raise DecodeError("dof", f"dof {dof} != 0 in a clock message")
        expected = CLOCK_SIZE
    if n != expected:
        raise DecodeError("length", f"{n} bytes, expected {expected} for kind {kind} dof {dof}")
    if zlib.crc32(data[:-CRC_SIZE]) != _CRC.unpack_from(data, n - CRC_SIZE)[0]:
        raise DecodeError("crc", "checksum mismatch")
    return kind, side, dof


def decode(data: Any) -> StateMsg | ClockMsg:
    """Decode and validate one message.

    Args:
        data: the received buffer (``bytes``, ``bytearray`` or ``memoryview``).

    Returns:
        A :class:`StateMsg` (kind STATE) or a :class:`ClockMsg` (PING / PONG).

    Raises:
        DecodeError: for anything that is not a valid message; never another exception.
    """
    if type(data) is not bytes:
        data = _as_bytes(data)
    # Fast path for a well-formed STATE message: header bytes compared in one go.
    dof = _STATE_HEAD.get(data[0:8])
    if dof is not None and len(data) == _STATE_LEN[dof]:
        if zlib.crc32(data[:-CRC_SIZE]) != _CRC.unpack_from(data, len(data) - CRC_SIZE)[0]:
            raise DecodeError("crc", "checksum mismatch")
        return _state_body(data, data[6], dof)
    kind, side, dof = _check_header(data)
    if kind == STATE:
        return _state_body(data, side, dof)
    epoch, seq, t0, t1, t2 = _CLOCK_DEC.unpack_from(data, 8)
    if epoch == 0:
        raise DecodeError("epoch", "epoch 0")
    for name, t in (("t0", t0), ("t1", t1), ("t2", t2)):
        r = _bad_time(t)
        if r:
            raise DecodeError(r, f"{name} {t!r} not finite in [0, {MAX_TIME_S:g}] s")
    return _make_clock(kind, side, epoch, seq, t0, t1, t2)


def _state_body(data: bytes, side: int, dof: int) -> StateMsg:
    vals = _STATE_DEC[dof].unpack_from(data, 8)
    epoch = vals[0]
    ts = vals[2]
    tr = vals[3]
    q = vals[4:4 + dof]
    dq = vals[4 + dof:]
    if epoch == 0:
        raise DecodeError("epoch", "epoch 0")
    if not 0.0 <= ts <= tr <= MAX_TIME_S:
        r = _bad_time(ts) or _bad_time(tr) or "time"
        raise DecodeError(r, f"t_sample {ts!r}, t_release {tr!r}: need 0 <= t_sample <= "
                             f"t_release <= {MAX_TIME_S:g} s, finite")
    for x in q:
        if not -MAX_ABS_Q <= x <= MAX_ABS_Q:
            r = "nonfinite" if not math.isfinite(x) else "magnitude"
            raise DecodeError(r, f"q {q!r} not finite within +-{MAX_ABS_Q:g} rad")
    for x in dq:
        if not -MAX_ABS_DQ <= x <= MAX_ABS_DQ:
            r = "nonfinite" if not math.isfinite(x) else "magnitude"
            raise DecodeError(r, f"dq {dq!r} not finite within +-{MAX_ABS_DQ:g} rad/s")
    return _make_state(side, epoch, vals[1], ts, tr, q, dq)


def decode_state(data: Any) -> StateMsg:
    """Decode and validate a STATE message.

    Raises:
        DecodeError: as :func:`decode`, and with reason ``"kind"`` for a valid PING / PONG.
    """
    msg = decode(data)
    if type(msg) is not StateMsg:
        raise DecodeError("kind", "expected a STATE message, got a clock message")
    return msg


def make_state(side: int, epoch: int, seq: int, t_sample: float, t_release: float,
               q: tuple[float, ...], dq: tuple[float, ...]) -> StateMsg:
    """A :class:`StateMsg` built without the dataclass ``__init__`` (~0.4 us instead of ~1.2 us).

    For trusted, in-process producers (a station's egress); :func:`encode_state` still
    validates every field before anything reaches the wire.
    """
    return _make_state(side, epoch, seq, t_sample, t_release, q, dq)
