# Over 600 lines on purpose: one wire format, its layout table, checks, encoders and decoders side by
# side, so a field is changed in one place (the Authenticator could move out, ~60 lines).
"""The wire message (version 2): a fixed little-endian ``struct`` layout with a MAC trailer.

Layout (all little-endian, no padding)::

    offset size  field
    0      4     magic      b"TLOP"
    4      1     version    u8, = VERSION (2); a message of another version is refused ("version")
    5      1     kind       u8, STATE=1, PING=2, PONG=3, HELLO=4
    6      1     side       u8, LOCAL=0, REMOTE=1 (the sender)
    7      1     dof        u8, 1..7 for STATE and HELLO, 0 for PING/PONG
    8      8     epoch      u64, random per sender process (new_epoch()), nonzero
    16     8     seq        u64, per-epoch sequence number (STATE, PING: the sender's; PONG: echoed)
    STATE (total 58 + 16 * dof bytes; 90 for two joints):
    24     8     t_sample   f64, sender clock when q/dq were sampled [s]
    32     8     t_release  f64, sender clock when the message left the sender [s]
    40     1     mode       u8, the sender's coupling mode (0 waiting, 1 ramping, 2 coupled, 3 holding)
    41     1     hold       u8, why the sender holds (0: it does not; codes in teleop.shared.core.coupling)
    42     8*dof q          f64 joint positions [rad]
    ..     8*dof dq         f64 joint velocities [rad/s]
    PING / PONG (total 64 bytes), NTP-style clock sync, 0.0 where not yet known:
    24     8     t0         f64, asker's send time, asker's clock [s]
    32     8     t1         f64, answerer's receive time, its clock [s]
    40     8     t2         f64, answerer's send time, its clock [s]
    HELLO (total 121 bytes), the session handshake (teleop.shared.protocol.handshake):
    24     16    nonce      the sender's random challenge
    40     8     echo_epoch u64, the epoch of the HELLO this one answers (0: none)
    48     16    echo_nonce that HELLO's nonce
    64     1     flags      bit 0: the sender has adopted echo_epoch as its peer; bit 1: time origin set
    65     8     scenario   digest of the scenario name        } what both stations must agree on
    73     8     scen_hash  digest of the scenario file        } (Agreement: each field apart, so a
    81     8     law        digest of the law and its gains    }  mismatch can be named)
    89     8     rate       f64 tick rate [Hz]
    97     8     origin     f64 agreed time origin [s] (0.0 when flag bit 1 is clear)
    last   16    mac        keyed BLAKE2b-128 over every byte before it (:class:`Authenticator`)

Times are on the sender's monotonic clock (e.g. ``time.monotonic()``), not wall-clock time:
they must lie in ``[0, MAX_TIME_S]`` (1e9 s, ~31 years of uptime), which the Unix epoch does
not.

**Authentication.** The MAC key is derived from the pair's 32-byte key and the session name
(:class:`Authenticator`), so only a holder of the pair key can make a message the peer
accepts, and a message of one session does not verify in another. Without a key (the
daemons' explicit ``--insecure``) the same layout is tagged with a public key
(:data:`INSECURE`): that catches corruption, as a CRC would, and nothing else.

:func:`screen` checks length, magic, version, kind, side, dof and the MAC, looking only at
the bytes (no object is built: cheap rejection of floods); :func:`decode` screens, then
validates every value and raises only :class:`DecodeError` (a ``ValueError`` with a short
``reason`` code) whatever it is given. The encoders apply the same checks and raise
``ValueError`` so that whatever is encoded decodes.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import secrets
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, NoReturn

from teleop.shared.side import Side

MAGIC: Final = b"TLOP"
VERSION: Final = 2

STATE: Final = 1
PING: Final = 2
PONG: Final = 3
HELLO: Final = 4
KINDS: Final = frozenset((STATE, PING, PONG, HELLO))

LOCAL: Final = Side.LOCAL.code  # 0
REMOTE: Final = Side.REMOTE.code  # 1
SIDES: Final = frozenset((LOCAL, REMOTE))

MIN_DOF: Final = 1
MAX_DOF: Final = 7
MAX_ABS_Q: Final = 100.0  # rad
MAX_ABS_DQ: Final = 1000.0  # rad/s
MAX_TIME_S: Final = 1e9  # s
MAX_MODE: Final = 3  # coupling modes 0..3 (teleop.shared.core.coupling)
MAX_HOLD: Final = 15  # hold-reason codes 0..15 (0: none)
MAX_RATE_HZ: Final = 1e6
U64_MAX: Final = 2**64 - 1

HEADER_SIZE: Final = 24
MAC_SIZE: Final = 16
KEY_SIZE: Final = 32
NONCE_SIZE: Final = 16
DIGEST_SIZE: Final = 8
CLOCK_SIZE: Final = HEADER_SIZE + 3 * 8 + MAC_SIZE  # 64
HELLO_SIZE: Final = HEADER_SIZE + NONCE_SIZE + 8 + NONCE_SIZE + 1 + 3 * DIGEST_SIZE + 2 * 8 + MAC_SIZE  # 121

FLAG_ADOPTED: Final = 1
FLAG_ORIGIN: Final = 2


def state_size(dof: int) -> int:
    """Encoded size of a STATE message with ``dof`` joints [bytes]: 58 + 16 * dof."""
    return HEADER_SIZE + 16 + 2 + 16 * dof + MAC_SIZE


# -- authentication ---------------------------------------------------------------------------

INSECURE_KEY: Final = b"teleop insecure: no pair key!!!!"  # public (32 bytes): integrity, no authenticity
assert len(INSECURE_KEY) == KEY_SIZE


class Authenticator:
    """Tags and checks messages with keyed BLAKE2b, 16-byte tags, one key per pair and session.

    The MAC key is ``BLAKE2b-256(session, key=pair_key, person="teleop-mac-v2")``: the pair's
    key never tags anything itself, and a session's messages do not verify in another.
    Immutable after construction; :meth:`tag` / :meth:`check` may be called from any thread
    (each call copies the keyed state, ~0.8 us for a 90-byte message).

    Args:
        pair_key: the pair's secret, :data:`KEY_SIZE` (32) bytes.
        session: the session (pair) name the daemons run under.
        secure: False only for the public :data:`INSECURE_KEY` (``--insecure``).
    """

    __slots__ = ("_base", "secure", "session")

    def __init__(self, pair_key: bytes, session: str = "", *, secure: bool = True) -> None:
        if not isinstance(pair_key, bytes) or len(pair_key) != KEY_SIZE:
            raise ValueError(f"a pair key is {KEY_SIZE} bytes")
        if secure and pair_key == INSECURE_KEY:
            raise ValueError("the public insecure key cannot be a pair key")
        mac_key = hashlib.blake2b(session.encode(), key=pair_key, digest_size=32, person=b"teleop-mac-v2").digest()
        self._base = hashlib.blake2b(key=mac_key, digest_size=MAC_SIZE)
        self.secure = secure
        self.session = session

    def tag(self, body: bytes) -> bytes:
        """The 16-byte tag of ``body`` (every byte of a message before its tag)."""
        h = self._base.copy()
        h.update(body)
        return h.digest()

    def check(self, data: bytes) -> bool:
        """Whether the last 16 bytes of ``data`` are the tag of the rest (constant-time compare)."""
        if len(data) <= MAC_SIZE:
            return False
        h = self._base.copy()
        h.update(memoryview(data)[:-MAC_SIZE])
        return hmac.compare_digest(h.digest(), data[-MAC_SIZE:])

    def __repr__(self) -> str:  # never the key
        return f"Authenticator(session={self.session!r}, secure={self.secure})"


def insecure(session: str = "") -> Authenticator:
    """The public-key authenticator of ``--insecure`` runs: integrity only, anyone can forge."""
    return Authenticator(INSECURE_KEY, session, secure=False)


INSECURE: Final = insecure("")
"""Default of the module's functions (tests, tools): catches corruption, authenticates nothing."""


def new_key() -> bytes:
    """A fresh random pair key (:data:`KEY_SIZE` bytes)."""
    return secrets.token_bytes(KEY_SIZE)


# -- messages -------------------------------------------------------------------------------------


class DecodeError(ValueError):
    """A received buffer is not a valid message.

    Attributes:
        reason: short machine-readable code, one of ``"type"``, ``"length"``, ``"magic"``,
            ``"version"``, ``"kind"``, ``"side"``, ``"dof"``, ``"mac"``, ``"epoch"``,
            ``"nonfinite"``, ``"magnitude"``, ``"time"``, ``"mode"``, ``"flags"``,
            ``"rate"``; suitable as a counter key.
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


SCREEN_REASONS: Final = ("length", "magic", "version", "kind", "side", "dof", "mac")
"""What :func:`screen` can refuse a buffer for (counter keys)."""
VALUE_REASONS: Final = ("type", "epoch", "nonfinite", "magnitude", "time", "mode", "flags", "rate")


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
        mode: the sender's coupling mode when it sampled (0-3, :mod:`teleop.shared.core.coupling`).
        hold: why the sender holds (a hold-reason code, 0: it does not hold).
    """

    side: int
    epoch: int
    seq: int
    t_sample: float
    t_release: float
    q: tuple[float, ...]
    dq: tuple[float, ...]
    mode: int = 0
    hold: int = 0

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self.q)


@dataclass(frozen=True, slots=True)
class ClockMsg:
    """A clock-synchronisation probe (NTP-style); see :mod:`teleop.shared.protocol.clock`.

    The asker sends ``PING`` with its own ``epoch``, a fresh ``seq`` and ``t0`` (``t1 = t2 =
    0``); the answerer sends ``PONG`` echoing ``epoch``, ``seq`` and ``t0`` and setting ``t1``
    (its receive time) and ``t2`` (its send time); the asker notes ``t3`` on receipt and uses
    the PONG only if it matches a PING it sent and has not had answered yet.

    Attributes:
        kind: ``PING`` (2) or ``PONG`` (3).
        side: sender, ``LOCAL`` or ``REMOTE``.
        epoch: the *asker's* epoch (echoed by the answerer) [u64].
        seq: the asker's probe number, echoed [u64].
        t0: asker's send time, asker's clock [s].
        t1: answerer's receive time, its clock [s] (0.0 in a PING).
        t2: answerer's send time, its clock [s] (0.0 in a PING).
    """

    kind: int
    side: int
    epoch: int
    seq: int
    t0: float
    t1: float
    t2: float


AGREEMENT_FIELDS: Final = ("scenario", "scenario_hash", "law", "dof", "rate", "time_origin")


@dataclass(frozen=True, slots=True)
class Agreement:
    """What two stations must share before they couple, field by field (see teleop.shared.protocol.handshake).

    Attributes:
        scenario: 8-byte digest of the scenario name.
        scenario_hash: 8-byte digest of the scenario file's content.
        law: 8-byte digest of the law's name and gains.
        dof: joints per arm (1-7).
        rate_hz: tick rate [Hz].
        time_origin: the agreed start on the monotonic clock [s] (``--start-at``), or None.
    """

    scenario: bytes
    scenario_hash: bytes
    law: bytes
    dof: int
    rate_hz: float
    time_origin: float | None

    def mismatch(self, other: Agreement) -> list[str]:
        """The names (of :data:`AGREEMENT_FIELDS`) of the fields that differ, in order."""
        out = []
        if self.scenario != other.scenario:
            out.append("scenario")
        if self.scenario_hash != other.scenario_hash:
            out.append("scenario_hash")
        if self.law != other.law:
            out.append("law")
        if self.dof != other.dof:
            out.append("dof")
        if self.rate_hz != other.rate_hz:
            out.append("rate")
        if self.time_origin != other.time_origin:
            out.append("time_origin")
        return out

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: digests in hex, values as they are."""
        return {"scenario": self.scenario.hex(), "scenario_hash": self.scenario_hash.hex(), "law": self.law.hex(),
                "dof": self.dof, "rate": self.rate_hz, "time_origin": self.time_origin}  # fmt: skip


@dataclass(frozen=True, slots=True)
class HelloMsg:
    """One step of the session handshake (:mod:`teleop.shared.protocol.handshake`).

    Attributes:
        side: sender, ``LOCAL`` or ``REMOTE``.
        epoch: the sender's epoch (the session it offers).
        seq: the sender's HELLO counter (increasing; a replay carries an old one).
        nonce: the sender's 16-byte challenge; a HELLO that echoes it proves a live key holder.
        echo_epoch: epoch of the HELLO this one answers (0: none yet).
        echo_nonce: that HELLO's nonce (16 bytes; zeros for none).
        adopted: the sender has adopted ``echo_epoch`` as its peer session.
        agreement: what the sender runs (scenario, law, dof, rate, time origin).
    """

    side: int
    epoch: int
    seq: int
    nonce: bytes
    echo_epoch: int
    echo_nonce: bytes
    adopted: bool
    agreement: Agreement


def new_epoch() -> int:
    """A fresh random nonzero u64 identifying this sender process (a "session")."""
    while True:
        e = secrets.randbits(64)
        if e:
            return e


def new_nonce() -> bytes:
    """A fresh random 16-byte HELLO challenge."""
    return secrets.token_bytes(NONCE_SIZE)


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


def _sender_problem(side: int, epoch: int, seq: int = 0) -> tuple[str, str] | None:
    """(reason, message) if a message's side, epoch or sequence number is invalid, else None."""
    if side not in SIDES:
        return "side", f"side {side!r} not in {{0, 1}}"
    if not 0 < epoch <= U64_MAX:
        return "epoch", f"epoch {epoch!r} not a nonzero u64"
    if not 0 <= seq <= U64_MAX:
        return "seq", f"seq {seq!r} not a u64"
    return None


def _state_problem(msg: StateMsg) -> tuple[str, str] | None:
    """(reason, message) if ``msg`` cannot be encoded or is invalid, else None."""
    if problem := _sender_problem(msg.side, msg.epoch, msg.seq):
        return problem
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
    if not (type(msg.mode) is int and 0 <= msg.mode <= MAX_MODE):
        return "mode", f"mode {msg.mode!r} not in [0, {MAX_MODE}]"
    if not (type(msg.hold) is int and 0 <= msg.hold <= MAX_HOLD):
        return "mode", f"hold {msg.hold!r} not in [0, {MAX_HOLD}]"
    return None


def _clock_problem(msg: ClockMsg) -> tuple[str, str] | None:
    if msg.kind not in (PING, PONG):
        return "kind", f"clock kind {msg.kind!r} not PING (2) or PONG (3)"
    if problem := _sender_problem(msg.side, msg.epoch, msg.seq):
        return problem
    for name, t in (("t0", msg.t0), ("t1", msg.t1), ("t2", msg.t2)):
        r = _bad_time(t)
        if r:
            return r, f"{name} {t!r} not finite in [0, {MAX_TIME_S:g}] s"
    return None


def _agreement_problem(a: Agreement) -> tuple[str, str] | None:
    for name in ("scenario", "scenario_hash", "law"):
        value = getattr(a, name)
        if not isinstance(value, bytes) or len(value) != DIGEST_SIZE:
            return "type", f"agreement {name} must be {DIGEST_SIZE} bytes"
    if not (type(a.dof) is int and MIN_DOF <= a.dof <= MAX_DOF):
        return "dof", f"agreement dof {a.dof!r} not in [{MIN_DOF}, {MAX_DOF}]"
    if not (isinstance(a.rate_hz, float | int) and 0.0 < a.rate_hz <= MAX_RATE_HZ):
        return "rate", f"agreement rate {a.rate_hz!r} not in (0, {MAX_RATE_HZ:g}] Hz"
    if a.time_origin is not None and not (isinstance(a.time_origin, float | int) and math.isfinite(a.time_origin)):
        return "nonfinite", f"agreement time origin {a.time_origin!r} not finite"
    return None


def _hello_problem(msg: HelloMsg) -> tuple[str, str] | None:
    if problem := _sender_problem(msg.side, msg.epoch):
        return problem
    if not (0 <= msg.seq <= U64_MAX and 0 <= msg.echo_epoch <= U64_MAX):
        return "seq", "seq / echo_epoch not a u64"
    for name in ("nonce", "echo_nonce"):
        value = getattr(msg, name)
        if not isinstance(value, bytes) or len(value) != NONCE_SIZE:
            return "type", f"{name} must be {NONCE_SIZE} bytes"
    if not isinstance(msg.agreement, Agreement):
        return "type", "agreement must be an Agreement"
    return _agreement_problem(msg.agreement)


# -- encoding ---------------------------------------------------------------------------------

# Precompiled layouts (everything but the MAC). Decoders unpack the part after the 8 fixed
# header bytes (epoch, seq, ...), the first 8 bytes being read by indexing.
_STATE_ENC: Final = {n: struct.Struct(f"<4sBBBBQQddBB{2 * n}d") for n in range(1, MAX_DOF + 1)}
_STATE_DEC: Final = {n: struct.Struct(f"<QQddBB{2 * n}d") for n in range(1, MAX_DOF + 1)}
_STATE_LEN: Final = {n: state_size(n) for n in range(1, MAX_DOF + 1)}
_CLOCK_ENC: Final = struct.Struct("<4sBBBBQQ3d")
_CLOCK_DEC: Final = struct.Struct("<QQ3d")
_HELLO_ENC: Final = struct.Struct("<4sBBBBQQ16sQ16sB8s8s8sdd")
_HELLO_DEC: Final = struct.Struct("<QQ16sQ16sB8s8s8sdd")
assert _HELLO_ENC.size + MAC_SIZE == HELLO_SIZE and _CLOCK_ENC.size + MAC_SIZE == CLOCK_SIZE
# The first 8 bytes of every well-formed STATE message -> its dof (decoder fast path).
_STATE_HEAD: Final = {MAGIC + bytes((VERSION, STATE, side, n)): n for n in _STATE_LEN for side in SIDES}
_ZERO8: Final = bytes(8)


def encode_state(msg: StateMsg, auth: Authenticator = INSECURE) -> bytes:
    """Encode a STATE message: ``58 + 16 * dof`` bytes, tagged by ``auth``.

    Raises:
        ValueError: a field is out of range (side, epoch, seq, dof, non-finite or too large
            values, times outside ``[0, 1e9]`` s, ``t_release < t_sample``, mode, hold) or of a
            wrong type.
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
            and 0 <= msg.mode <= MAX_MODE
            and 0 <= msg.hold <= MAX_HOLD
            and _bad_float(q, MAX_ABS_Q) is None
            and _bad_float(dq, MAX_ABS_DQ) is None
        ):
            s = _STATE_ENC.get(dof)
            if s is not None:
                head = s.pack(MAGIC, VERSION, STATE, msg.side, dof, msg.epoch, msg.seq,
                              ts, tr, msg.mode, msg.hold, *q, *dq)  # fmt: skip
                return head + auth.tag(head)
    except (TypeError, AttributeError, struct.error):
        pass
    _raise_problem(_state_problem, msg)


def encode_clock(msg: ClockMsg, auth: Authenticator = INSECURE) -> bytes:
    """Encode a PING or PONG message: 64 bytes, tagged by ``auth``.

    Raises:
        ValueError: a field is out of range (kind, side, epoch, seq, times) or of a wrong type.
    """
    try:
        if _clock_problem(msg) is None:
            head = _CLOCK_ENC.pack(MAGIC, VERSION, msg.kind, msg.side, 0, msg.epoch, msg.seq,
                                   msg.t0, msg.t1, msg.t2)  # fmt: skip
            return head + auth.tag(head)
    except (TypeError, AttributeError, struct.error):
        pass
    _raise_problem(_clock_problem, msg)


def encode_hello(msg: HelloMsg, auth: Authenticator = INSECURE) -> bytes:
    """Encode a HELLO message: 121 bytes, tagged by ``auth``.

    Raises:
        ValueError: a field is out of range or of a wrong type.
    """
    try:
        if _hello_problem(msg) is None:
            a = msg.agreement
            flags = (FLAG_ADOPTED if msg.adopted else 0) | (FLAG_ORIGIN if a.time_origin is not None else 0)
            head = _HELLO_ENC.pack(MAGIC, VERSION, HELLO, msg.side, a.dof, msg.epoch, msg.seq, msg.nonce,
                                   msg.echo_epoch, msg.echo_nonce, flags, a.scenario, a.scenario_hash, a.law,
                                   float(a.rate_hz), 0.0 if a.time_origin is None else float(a.time_origin))  # fmt: skip
            return head + auth.tag(head)
    except (TypeError, AttributeError, struct.error):
        pass
    _raise_problem(_hello_problem, msg)


def _raise_problem(check: Callable[[Any], tuple[str, str] | None], msg: Any) -> NoReturn:
    """Raise the ValueError explaining why ``msg`` could not be encoded."""
    try:
        problem = check(msg)
    except (TypeError, AttributeError) as exc:
        raise ValueError(f"cannot encode {msg!r}: {exc}") from None
    if problem is None:
        raise ValueError(f"cannot encode {msg!r}: a field has a wrong type")
    raise ValueError(f"{problem[0]}: {problem[1]}")


# -- screening: bytes only, no object ---------------------------------------------------------


def _header_problem(data: bytes) -> tuple[str, str] | tuple[int, int, int]:
    """``(reason, message)`` if the length or a header byte is wrong, else ``(kind, side, dof)``."""
    n = len(data)
    if n < HEADER_SIZE + MAC_SIZE:
        return "length", f"{n} bytes, shorter than any message"
    if data[0:4] != MAGIC:
        return "magic", f"magic {bytes(data[0:4])!r} != {MAGIC!r}"
    version = data[4]
    if version != VERSION:
        return "version", f"version {version} != {VERSION}"
    kind = data[5]
    side = data[6]
    dof = data[7]
    if kind not in KINDS:
        return "kind", f"kind {kind} not in {{1, 2, 3, 4}}"
    if side not in SIDES:
        return "side", f"side {side} not in {{0, 1}}"
    if kind == STATE or kind == HELLO:
        if not MIN_DOF <= dof <= MAX_DOF:
            return "dof", f"dof {dof} not in [{MIN_DOF}, {MAX_DOF}]"
        expected = _STATE_LEN[dof] if kind == STATE else HELLO_SIZE
    else:
        if dof != 0:
            return "dof", f"dof {dof} != 0 in a clock message"
        expected = CLOCK_SIZE
    if n != expected:
        return "length", f"{n} bytes, expected {expected} for kind {kind} dof {dof}"
    return kind, side, dof


def screen(data: bytes, auth: Authenticator = INSECURE) -> str | None:
    """Why ``data`` (bytes) is not an authentic message of this version, or None if it is.

    Looks at the length, the eight header bytes and the MAC only: nothing is built, so a flood
    of refused messages costs a slice, a dict look-up and at most one BLAKE2b (~1 us each).
    The reason is one of :data:`SCREEN_REASONS`.
    """
    dof = _STATE_HEAD.get(data[0:8])
    if dof is None or len(data) != _STATE_LEN[dof]:
        head = _header_problem(data)
        if isinstance(head[0], str):
            return head[0]
    return None if auth.check(data) else "mac"


# -- decoding ---------------------------------------------------------------------------------

# Build decoded messages without the frozen-dataclass __init__ (which goes through
# object.__setattr__ per field, ~1.2 us for StateMsg): set the slots through their member
# descriptors instead (~0.4 us). The result is an ordinary, equal, frozen instance.
_new = object.__new__
_S_SET = tuple(StateMsg.__dict__[f].__set__ for f in StateMsg.__slots__)
_C_SET = tuple(ClockMsg.__dict__[f].__set__ for f in ClockMsg.__slots__)


def _make_state(side: int, epoch: int, seq: int, ts: float, tr: float,
                q: tuple[float, ...], dq: tuple[float, ...], mode: int, hold: int) -> StateMsg:  # fmt: skip
    s0, s1, s2, s3, s4, s5, s6, s7, s8 = _S_SET
    m: StateMsg = _new(StateMsg)
    s0(m, side)
    s1(m, epoch)
    s2(m, seq)
    s3(m, ts)
    s4(m, tr)
    s5(m, q)
    s6(m, dq)
    s7(m, mode)
    s8(m, hold)
    return m


def _make_clock(kind: int, side: int, epoch: int, seq: int, t0: float, t1: float, t2: float) -> ClockMsg:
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


def decode(data: Any, auth: Authenticator = INSECURE) -> StateMsg | ClockMsg | HelloMsg:
    """Decode, authenticate and validate one message.

    Args:
        data: the received buffer (``bytes``, ``bytearray`` or ``memoryview``).
        auth: the pair's authenticator (the public :data:`INSECURE` one by default).

    Returns:
        A :class:`StateMsg`, :class:`ClockMsg` (PING / PONG) or :class:`HelloMsg`.

    Raises:
        DecodeError: for anything that is not a valid, authentic message; never another exception.
    """
    if type(data) is not bytes:
        data = _as_bytes(data)
    # Fast path for a well-formed STATE message: header bytes compared in one go.
    dof = _STATE_HEAD.get(data[0:8])
    if dof is not None and len(data) == _STATE_LEN[dof]:
        if not auth.check(data):
            raise DecodeError("mac", "authentication tag mismatch (wrong pair key, forged or corrupt)")
        return _state_body(data, data[6], dof)
    head = _header_problem(data)
    if isinstance(head[0], str):
        raise DecodeError(head[0], str(head[1]))
    if not auth.check(data):
        raise DecodeError("mac", "authentication tag mismatch (wrong pair key, forged or corrupt)")
    return decode_screened(data)


def decode_screened(data: bytes) -> StateMsg | ClockMsg | HelloMsg:
    """Decode and validate a message :func:`screen` passed (its MAC is not checked again).

    Raises:
        DecodeError: for a value out of range (a NaN, a time before 0, ...).
    """
    kind = data[5]
    side = data[6]
    if kind == STATE:
        return _state_body(data, side, data[7])
    if kind == HELLO:
        return _hello_body(data, side, data[7])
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
    mode = vals[4]
    hold = vals[5]
    q = vals[6 : 6 + dof]
    dq = vals[6 + dof :]
    if epoch == 0:
        raise DecodeError("epoch", "epoch 0")
    if not 0.0 <= ts <= tr <= MAX_TIME_S:
        r = _bad_time(ts) or _bad_time(tr) or "time"
        raise DecodeError(
            r, f"t_sample {ts!r}, t_release {tr!r}: need 0 <= t_sample <= t_release <= {MAX_TIME_S:g} s, finite"
        )
    if mode > MAX_MODE or hold > MAX_HOLD:
        raise DecodeError("mode", f"mode {mode} / hold {hold} out of range")
    for x in q:
        if not -MAX_ABS_Q <= x <= MAX_ABS_Q:
            r = "nonfinite" if not math.isfinite(x) else "magnitude"
            raise DecodeError(r, f"q {q!r} not finite within +-{MAX_ABS_Q:g} rad")
    for x in dq:
        if not -MAX_ABS_DQ <= x <= MAX_ABS_DQ:
            r = "nonfinite" if not math.isfinite(x) else "magnitude"
            raise DecodeError(r, f"dq {dq!r} not finite within +-{MAX_ABS_DQ:g} rad/s")
    return _make_state(side, epoch, vals[1], ts, tr, q, dq, mode, hold)


def _hello_body(data: bytes, side: int, dof: int) -> HelloMsg:
    epoch, seq, nonce, echo_epoch, echo_nonce, flags, scen, scen_hash, law, rate, origin = _HELLO_DEC.unpack_from(
        data, 8
    )
    if epoch == 0:
        raise DecodeError("epoch", "epoch 0")
    if flags & ~(FLAG_ADOPTED | FLAG_ORIGIN):
        raise DecodeError("flags", f"unknown flags {flags:#x}")
    if not 0.0 < rate <= MAX_RATE_HZ:
        raise DecodeError(
            "rate" if math.isfinite(rate) else "nonfinite", f"rate {rate!r} not in (0, {MAX_RATE_HZ:g}] Hz"
        )
    if not math.isfinite(origin):
        raise DecodeError("nonfinite", f"time origin {origin!r}")
    if not flags & FLAG_ORIGIN and data[97:105] != _ZERO8:  # absent: exactly +0.0 (so it re-encodes the same)
        raise DecodeError("flags", f"time origin {origin!r} without its flag")
    agreement = Agreement(scen, scen_hash, law, dof, rate, origin if flags & FLAG_ORIGIN else None)
    return HelloMsg(side, epoch, seq, nonce, echo_epoch, echo_nonce, bool(flags & FLAG_ADOPTED), agreement)


def decode_state(data: Any, auth: Authenticator = INSECURE) -> StateMsg:
    """Decode and validate a STATE message.

    Raises:
        DecodeError: as :func:`decode`, and with reason ``"kind"`` for a valid clock or HELLO message.
    """
    msg = decode(data, auth)
    if type(msg) is not StateMsg:
        raise DecodeError("kind", "expected a STATE message, got a clock or HELLO message")
    return msg


def make_state(side: int, epoch: int, seq: int, t_sample: float, t_release: float,
               q: tuple[float, ...], dq: tuple[float, ...], mode: int = 0, hold: int = 0) -> StateMsg:  # fmt: skip
    """A :class:`StateMsg` built without the dataclass ``__init__`` (~0.4 us instead of ~1.2 us).

    For trusted, in-process producers (a station's egress); :func:`encode_state` still
    validates every field before anything reaches the wire.
    """
    return _make_state(side, epoch, seq, t_sample, t_release, q, dq, mode, hold)
