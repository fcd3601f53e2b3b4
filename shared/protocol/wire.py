# Over 600 lines on purpose: the layout, its MAC and the keys it is checked under are one contract; split, it is spelled twice.
"""The wire message (version 4): a fixed little-endian ``struct`` layout with a MAC trailer.

Layout (all little-endian, no padding)::

    offset size  field
    0      4     magic      b"TLOP"
    4      1     version    u8, = VERSION (4); a message of another version is refused ("version")
    5      1     kind       u8, STATE=1, PING=2, PONG=3, HELLO=4
    6      1     side       u8, LOCAL=0, REMOTE=1 (the sender)
    7      1     dof        u8, 1..7 for STATE and HELLO, 0 for PING/PONG
    8      8     epoch      u64, random per sender process (new_epoch()), nonzero
    16     8     seq        u64, per-epoch sequence number (STATE, PING: the sender's; PONG: echoed;
                            HELLO: the sender's wall clock at sending [us], strictly increasing)
    STATE (total 58 + 24 * dof bytes; 106 for two joints):
    24     8     t_sample   f64, sender clock when q/dq were sampled [s]
    32     8     t_release  f64, sender clock when the message left the sender [s]
    40     1     mode       u8, the sender's coupling mode (0 waiting, 1 ramping, 2 coupled, 3 holding)
    41     1     hold       u8, why the sender holds (0: it does not; codes in teleop.shared.core.coupling)
    42     8*dof q          f64 joint positions [rad]
    ..     8*dof dq         f64 joint velocities [rad/s]
    ..     8*dof energy     f64 the sender's passivity layer's energy in per channel [J], in [0, 1e12]
                            (docs/PASSIVITY.md; all 0: the layer off, or nothing booked yet)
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
    last   16    mac        keyed BLAKE2b-128 over every byte before it (:class:`Authenticator`): a HELLO
                            under the pair's session key, STATE, PING and PONG under the per-run key
                            both stations derive once the handshake adopted each other
                            (:meth:`Authenticator.for_run`), so nothing of an earlier run verifies

Times are on the sender's monotonic clock, in ``[0, MAX_TIME_S]`` (1e9 s, ~31 years of
uptime; the Unix epoch is not). The MAC key is derived from the pair's key and the session name
(:class:`Authenticator`), and per run from both stations' epochs and nonces; ``--insecure`` tags with the public :data:`INSECURE` key, which only
catches corruption. :func:`screen` checks length, header bytes and MAC without building
anything; :func:`decode` also validates every value and raises only :class:`DecodeError`. The
encoders apply the same checks (``ValueError``), so whatever is encoded decodes.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import secrets
import struct
from collections.abc import Callable
from dataclasses import astuple, dataclass
from typing import Any, Final, NoReturn

from teleop.shared.side import Side

MAGIC: Final = b"TLOP"
VERSION: Final = 4  # 4: the energy in of the passivity layer in STATE (3: the per-run key; 2: one key for every run)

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
MAX_ENERGY: Final = 1e12  # J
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
    """Encoded size of a STATE message with ``dof`` joints [bytes]: 58 + 24 * dof."""
    return HEADER_SIZE + 16 + 2 + 24 * dof + MAC_SIZE


# -- authentication ---------------------------------------------------------------------------

INSECURE_KEY: Final = b"teleop insecure: no pair key!!!!"  # public (32 bytes): integrity, no authenticity
assert len(INSECURE_KEY) == KEY_SIZE


class Authenticator:
    """Tags and checks messages with keyed BLAKE2b (16-byte tags), one MAC key per pair and session:
    ``BLAKE2b-256(session, key=pair_key, person="teleop-mac-v2")``. Immutable: any thread may call
    :meth:`tag` / :meth:`check` (~0.8 us for a 90-byte message). :meth:`for_run` gives the per-run
    authenticator of one handshake; :meth:`derived` the one of a key derived one way from this one.

    Args:
        pair_key: the pair's secret (or a key derived from it), :data:`KEY_SIZE` (32) bytes.
        session: the session (pair) name the daemons run under.
        secure: False only for the public :data:`INSECURE_KEY` (``--insecure``) and keys derived from it.
    """

    __slots__ = ("_base", "_key", "_mac_key", "secure", "session")

    def __init__(self, pair_key: bytes, session: str = "", *, secure: bool = True) -> None:
        if not isinstance(pair_key, bytes) or len(pair_key) != KEY_SIZE:
            raise ValueError(f"a pair key is {KEY_SIZE} bytes")
        if secure and pair_key == INSECURE_KEY:
            raise ValueError("the public insecure key cannot be a pair key")
        self._key = pair_key
        self._mac_key = hashlib.blake2b(
            session.encode(), key=pair_key, digest_size=32, person=b"teleop-mac-v2"
        ).digest()
        self._base = hashlib.blake2b(key=self._mac_key, digest_size=MAC_SIZE)
        self.secure = secure
        self.session = session

    def derived(self, purpose: str) -> Authenticator:
        """The authenticator of :func:`derive_key` (``purpose``: "operator", "status") of this key, same session."""
        return Authenticator(derive_key(self._key, purpose), self.session, secure=self.secure)

    def for_run(self, local: tuple[int, bytes], remote: tuple[int, bytes]) -> Authenticator:
        """The per-run authenticator of one handshake: its MAC key is ``BLAKE2b-256(local epoch, nonce,
        remote epoch, nonce; key = this session's MAC key, person "teleop-run-v3")``, the same on both
        stations; ``local`` / ``remote``: each side's ``(epoch, nonce)``. States, PINGs and PONGs of
        another run (another epoch or nonce on either side) fail it."""
        run = hashlib.blake2b(_RUN_ID.pack(local[0], local[1], remote[0], remote[1]), key=self._mac_key,
                              digest_size=32, person=b"teleop-run-v3").digest()  # fmt: skip
        out: Authenticator = object.__new__(Authenticator)
        out._key, out._mac_key = self._key, run
        out._base = hashlib.blake2b(key=run, digest_size=MAC_SIZE)
        out.secure, out.session = self.secure, self.session
        return out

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


_RUN_ID: Final = struct.Struct("<Q16sQ16s")
DERIVED_PURPOSES: Final = ("operator", "status")


def derive_key(key: bytes, purpose: str) -> bytes:
    """A key derived one way from ``key`` for ``purpose`` (:data:`DERIVED_PURPOSES`):
    ``BLAKE2b-256(purpose, key=key, person="teleop-derive-v1")``. The chain is pair key -> operator
    key -> status key: whoever holds one can derive the next, never the one before."""
    if purpose not in DERIVED_PURPOSES:
        raise ValueError(f"purpose {purpose!r} not in {DERIVED_PURPOSES}")
    return hashlib.blake2b(purpose.encode(), key=key, digest_size=32, person=b"teleop-derive-v1").digest()


def seal(payload: bytes, auth: Authenticator, key_expr: str) -> bytes:
    """``payload`` (a JSON document: a set-point, status record, feedback) with the 16-byte tag of
    ``key_expr`` (the Zenoh key it is put on) and the payload appended: a record cannot move keys."""
    return payload + auth.tag(key_expr.encode() + b"\0" + payload)


def unseal(data: bytes, auth: Authenticator | None, key_expr: str) -> bytes | None:
    """The payload of a :func:`seal`-ed message, or None when its tag fails ``auth`` (or it is too
    short). ``auth`` None: the payload unverified (a console given no key)."""
    if len(data) <= MAC_SIZE:
        return None
    payload = data[:-MAC_SIZE]
    if auth is None:
        return payload
    ok = hmac.compare_digest(auth.tag(key_expr.encode() + b"\0" + payload), data[-MAC_SIZE:])
    return payload if ok else None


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
    """A received buffer is not a valid message; ``reason`` (a counter key) is one of
    :data:`SCREEN_REASONS` or :data:`VALUE_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


SCREEN_REASONS: Final = ("length", "magic", "version", "kind", "side", "dof", "mac")
"""What :func:`screen` can refuse a buffer for (counter keys)."""
VALUE_REASONS: Final = ("type", "epoch", "nonfinite", "magnitude", "time", "mode", "flags", "rate")


@dataclass(frozen=True, slots=True)
class StateMsg:
    """One sample of a station's arm state (the fields as in the layout above)."""

    side: int  # the sender, LOCAL (0) or REMOTE (1)
    epoch: int  # the sender process's identity, a random nonzero u64 (new_epoch)
    seq: int  # per-epoch sequence number, u64, one up per message sent
    t_sample: float  # sender's monotonic clock when q / dq were sampled [s]
    t_release: float  # when the message was released [s], >= t_sample (emulated egress delay plus queueing)
    q: tuple[float, ...]  # joint positions [rad], |q_i| <= 100
    dq: tuple[float, ...]  # joint velocities [rad/s], |dq_i| <= 1000
    mode: int = 0  # the sender's coupling mode when it sampled (0-3, teleop.shared.core.coupling)
    hold: int = 0  # why the sender holds (a hold-reason code, 0: it does not)
    energy: tuple[float, ...] = ()  # the passivity layer's energy in per channel [J], () for all zeros

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self.q)


@dataclass(frozen=True, slots=True)
class ClockMsg:
    """A clock-synchronisation probe (NTP-style; :mod:`teleop.shared.protocol.clock`,
    :class:`teleop.shared.protocol.handshake.ClockExchange`)."""

    kind: int  # PING (2) or PONG (3)
    side: int  # the sender
    epoch: int  # the *asker's* epoch, echoed by the answerer
    seq: int  # the asker's probe number, echoed
    t0: float  # asker's send time, asker's clock [s]
    t1: float  # answerer's receive time, its clock [s] (0.0 in a PING)
    t2: float  # answerer's send time, its clock [s] (0.0 in a PING)


AGREEMENT_FIELDS: Final = ("scenario", "scenario_hash", "law", "dof", "rate", "time_origin")


@dataclass(frozen=True, slots=True)
class Agreement:
    """What two stations must share before they couple, field by field (see teleop.shared.protocol.handshake)."""

    scenario: bytes  # 8-byte digest of the scenario name
    scenario_hash: bytes  # 8-byte digest of the scenario file's content
    law: bytes  # 8-byte digest of the law's name and gains
    dof: int  # joints per arm (1-7)
    rate_hz: float  # tick rate [Hz]
    time_origin: float | None  # the agreed start on the monotonic clock [s] (--start-at), or None

    def mismatch(self, other: Agreement) -> list[str]:
        """The names (of :data:`AGREEMENT_FIELDS`) of the fields that differ, in order."""
        return [n for n, a, b in zip(AGREEMENT_FIELDS, astuple(self), astuple(other), strict=True) if a != b]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, keyed by :data:`AGREEMENT_FIELDS`: digests in hex, values as they are."""
        return {n: v.hex() if isinstance(v, bytes) else v for n, v in zip(AGREEMENT_FIELDS, astuple(self), strict=True)}


@dataclass(frozen=True, slots=True)
class HelloMsg:
    """One step of the session handshake (:mod:`teleop.shared.protocol.handshake`)."""

    side: int  # the sender
    epoch: int  # the sender's epoch (the session it offers)
    seq: int  # the sender's HELLO counter (increasing; a replay carries an old one)
    nonce: bytes  # the sender's 16-byte challenge; a HELLO that echoes it proves a live key holder
    echo_epoch: int  # epoch of the HELLO this one answers (0: none yet)
    echo_nonce: bytes  # that HELLO's nonce (16 bytes; zeros for none)
    adopted: bool  # the sender has adopted echo_epoch as its peer session
    agreement: Agreement  # what the sender runs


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


def _times_problem(**times: float) -> tuple[str, str] | None:
    for name, t in times.items():
        if r := _bad_time(t):
            return r, f"{name} {t!r} not finite in [0, {MAX_TIME_S:g}] s"
    return None


def _state_fine(m: StateMsg) -> bool:
    """The fast check: every value in range (False for a NaN); ``struct`` checks the integers' widths."""
    return (0.0 <= m.t_sample <= m.t_release <= MAX_TIME_S and len(m.dq) == len(m.q) and m.side in SIDES
            and m.epoch > 0 and 0 <= m.mode <= MAX_MODE and 0 <= m.hold <= MAX_HOLD
            and _bad_float(m.q, MAX_ABS_Q) is None and _bad_float(m.dq, MAX_ABS_DQ) is None
            and (not m.energy or (len(m.energy) == len(m.q) and _bad_energy(m.energy) is None)))  # fmt: skip


def _bad_energy(values: tuple[float, ...]) -> str | None:
    """Reason code if an energy is non-finite, negative (-0.0 too: it would not re-encode to its own
    bytes, as all zeros decode to ()) or above MAX_ENERGY, else None."""
    for x in values:
        if not 0.0 <= x <= MAX_ENERGY or math.copysign(1.0, x) < 0.0:
            return "nonfinite" if not math.isfinite(x) else "magnitude"
    return None


def _signed_zero(values: tuple[float, ...]) -> bool:
    """Whether an all-zero energy holds a -0.0 (then it is kept, to be refused, not read as ())."""
    return any(math.copysign(1.0, x) < 0.0 for x in values)


def _state_problem(msg: StateMsg) -> tuple[str, str] | None:
    """(reason, message) if ``msg`` cannot be encoded or is invalid, else None."""
    if problem := _sender_problem(msg.side, msg.epoch, msg.seq):
        return problem
    dof = len(msg.q)
    if not MIN_DOF <= dof <= MAX_DOF:
        return "dof", f"dof {dof} not in [{MIN_DOF}, {MAX_DOF}]"
    if len(msg.dq) != dof:
        return "dof", f"len(dq) {len(msg.dq)} != len(q) {dof}"
    if problem := _times_problem(t_sample=msg.t_sample, t_release=msg.t_release):
        return problem
    if not msg.t_release >= msg.t_sample:
        return "time", f"t_release {msg.t_release!r} < t_sample {msg.t_sample!r}"
    if not (type(msg.mode) is int and 0 <= msg.mode <= MAX_MODE):
        return "mode", f"mode {msg.mode!r} not in [0, {MAX_MODE}]"
    if not (type(msg.hold) is int and 0 <= msg.hold <= MAX_HOLD):
        return "mode", f"hold {msg.hold!r} not in [0, {MAX_HOLD}]"
    if r := _bad_float(msg.q, MAX_ABS_Q):
        return r, f"q {msg.q!r} not finite within +-{MAX_ABS_Q:g} rad"
    if r := _bad_float(msg.dq, MAX_ABS_DQ):
        return r, f"dq {msg.dq!r} not finite within +-{MAX_ABS_DQ:g} rad/s"
    if msg.energy and len(msg.energy) != dof:
        return "dof", f"len(energy) {len(msg.energy)} != len(q) {dof}"
    if msg.energy and (r := _bad_energy(msg.energy)):
        return r, f"energy {msg.energy!r} not finite within [0, {MAX_ENERGY:g}] J"
    return None


def _clock_problem(msg: ClockMsg) -> tuple[str, str] | None:
    if msg.kind not in (PING, PONG):
        return "kind", f"clock kind {msg.kind!r} not PING (2) or PONG (3)"
    return _sender_problem(msg.side, msg.epoch, msg.seq) or _times_problem(t0=msg.t0, t1=msg.t1, t2=msg.t2)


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
_STATE_ENC: Final = {n: struct.Struct(f"<4sBBBBQQddBB{3 * n}d") for n in range(1, MAX_DOF + 1)}
_STATE_DEC: Final = {n: struct.Struct(f"<QQddBB{3 * n}d") for n in range(1, MAX_DOF + 1)}
_NO_ENERGY: Final = {n: (0.0,) * n for n in range(1, MAX_DOF + 1)}
_STATE_LEN: Final = {n: state_size(n) for n in range(1, MAX_DOF + 1)}
_CLOCK_ENC: Final = struct.Struct("<4sBBBBQQ3d")
_CLOCK_DEC: Final = struct.Struct("<QQ3d")
_HELLO_ENC: Final = struct.Struct("<4sBBBBQQ16sQ16sB8s8s8sdd")
_HELLO_DEC: Final = struct.Struct("<QQ16sQ16sB8s8s8sdd")
assert _HELLO_ENC.size + MAC_SIZE == HELLO_SIZE and _CLOCK_ENC.size + MAC_SIZE == CLOCK_SIZE
# The first 8 bytes of every well-formed STATE message -> its dof (screening fast path).
_STATE_HEAD: Final = {MAGIC + bytes((VERSION, STATE, side, n)): n for n in _STATE_LEN for side in SIDES}
_ZERO8: Final = bytes(8)


def encode_state(msg: StateMsg, auth: Authenticator = INSECURE) -> bytes:
    """Encode a STATE message: ``58 + 24 * dof`` bytes, tagged by ``auth`` (``energy`` () as zeros).

    Raises:
        ValueError: a field is out of range (side, epoch, seq, dof, non-finite or too large
            values, times outside ``[0, 1e9]`` s, ``t_release < t_sample``, mode, hold, an energy
            not in ``[0, 1e12]`` J or not one per joint) or of a wrong type.
    """
    try:
        s = _STATE_ENC.get(len(msg.q))
        if s is not None and _state_fine(msg):
            head = s.pack(MAGIC, VERSION, STATE, msg.side, len(msg.q), msg.epoch, msg.seq,
                          msg.t_sample, msg.t_release, msg.mode, msg.hold, *msg.q, *msg.dq,
                          *(msg.energy or _NO_ENERGY[len(msg.q)]))  # fmt: skip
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


def _header_problem(data: bytes) -> tuple[str, str] | None:
    """``(reason, message)`` if the length or a header byte is wrong, else None."""
    n = len(data)
    if n < HEADER_SIZE + MAC_SIZE:
        return "length", f"{n} bytes, shorter than any message"
    if data[0:4] != MAGIC:
        return "magic", f"magic {bytes(data[0:4])!r} != {MAGIC!r}"
    version = data[4]
    if version != VERSION:
        return "version", f"version {version} != {VERSION} (a teleop of another release: run the same on both stations)"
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
    return None


def _screen(data: bytes, auth: Authenticator) -> tuple[str, str] | None:
    dof = _STATE_HEAD.get(data[0:8])  # a well-formed STATE header: its bytes compared in one go
    if dof is None or len(data) != _STATE_LEN[dof]:
        if problem := _header_problem(data):
            return problem
    return None if auth.check(data) else ("mac", "authentication tag mismatch (wrong pair key, forged or corrupt)")


def screen(data: bytes, auth: Authenticator = INSECURE) -> str | None:
    """Why ``data`` (bytes) is not an authentic message of this version, or None if it is.

    Looks at the length, the eight header bytes and the MAC only: nothing is built, so a flood
    of refused messages costs a slice, a dict look-up and at most one BLAKE2b (~1 us each).
    The reason is one of :data:`SCREEN_REASONS`.
    """
    problem = _screen(data, auth)
    return None if problem is None else problem[0]


# -- decoding ---------------------------------------------------------------------------------

# Build a StateMsg without the frozen-dataclass __init__ (object.__setattr__ per field, ~1.2 us):
# its slots set through their member descriptors (~0.4 us) give an ordinary, equal, frozen instance.
_new = object.__new__
_S_SET = tuple(StateMsg.__dict__[f].__set__ for f in StateMsg.__slots__)


def make_state(side: int, epoch: int, seq: int, t_sample: float, t_release: float,
               q: tuple[float, ...], dq: tuple[float, ...], mode: int = 0, hold: int = 0,
               energy: tuple[float, ...] = ()) -> StateMsg:  # fmt: skip
    """A :class:`StateMsg` built without the dataclass ``__init__`` (~0.4 us instead of ~1.2 us),
    for the decoder and trusted in-process producers (:func:`encode_state` still validates it)."""
    s0, s1, s2, s3, s4, s5, s6, s7, s8, s9 = _S_SET
    m: StateMsg = _new(StateMsg)
    s0(m, side)
    s1(m, epoch)
    s2(m, seq)
    s3(m, t_sample)
    s4(m, t_release)
    s5(m, q)
    s6(m, dq)
    s7(m, mode)
    s8(m, hold)
    s9(m, energy)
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
    if problem := _screen(data, auth):
        raise DecodeError(*problem)
    return decode_screened(data)


def decode_screened(data: bytes) -> StateMsg | ClockMsg | HelloMsg:
    """Decode and validate a message :func:`screen` passed (its MAC is not checked again).

    Raises:
        DecodeError: for a value out of range (a NaN, a time before 0, ...).
    """
    kind = data[5]
    side = data[6]
    dof = data[7]
    if kind == HELLO:
        return _hello_body(data, side, dof)
    msg: StateMsg | ClockMsg
    if kind == STATE:
        vals = _STATE_DEC[dof].unpack_from(data, 8)
        energy = vals[6 + 2 * dof :]
        msg = make_state(side, vals[0], vals[1], vals[2], vals[3], vals[6 : 6 + dof], vals[6 + dof : 6 + 2 * dof],
                         vals[4], vals[5], energy if any(energy) or _signed_zero(energy) else ())  # fmt: skip
        if _state_fine(msg):
            return msg
        problem = _state_problem(msg)
    else:
        msg = ClockMsg(kind, side, *_CLOCK_DEC.unpack_from(data, 8))
        if (problem := _clock_problem(msg)) is None:
            return msg
    raise DecodeError(*(problem or ("type", "a value out of range")))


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
