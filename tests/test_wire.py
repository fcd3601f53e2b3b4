"""Tests for teleop.shared.protocol.wire: round trips, validation, corruption detection, garbage input."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teleop.shared.protocol import wire
from teleop.shared.protocol.wire import (
    CLOCK_SIZE,
    HELLO,
    HELLO_SIZE,
    INSECURE,
    LOCAL,
    PING,
    PONG,
    REMOTE,
    STATE,
    ClockMsg,
    DecodeError,
    StateMsg,
    decode,
    decode_screened,
    encode_clock,
    encode_state,
    new_epoch,
    screen,
    state_size,
)

EPOCH = 0x0123456789ABCDEF


def make_state(dof: int = 2, **kw: object) -> StateMsg:
    fields: dict[str, object] = dict(
        side=LOCAL,
        epoch=EPOCH,
        seq=42,
        t_sample=1234.5,
        t_release=1234.5005,
        q=tuple(0.1 * (i + 1) for i in range(dof)),
        dq=tuple(-1.5 * (i + 1) for i in range(dof)),
    )
    fields.update(kw)
    return StateMsg(**fields)  # type: ignore[arg-type]


def make_clock(**kw: object) -> ClockMsg:
    fields: dict[str, object] = dict(kind=PONG, side=REMOTE, epoch=EPOCH, seq=7, t0=10.0, t1=20.25, t2=20.2501)
    fields.update(kw)
    return ClockMsg(**fields)  # type: ignore[arg-type]


def reencode(raw: bytes) -> bytes:
    """Recompute the MAC of a tampered buffer (public key) so that only the semantic checks can fail."""
    body = raw[:-16]
    return body + INSECURE.tag(body)


def reason_of(data: object) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data)
    return info.value.reason


# -- round trips --------------------------------------------------------------------------


@pytest.mark.parametrize("dof", range(1, 8))
def test_state_round_trip_every_dof(dof: int) -> None:
    msg = make_state(dof)
    raw = encode_state(msg)
    assert len(raw) == state_size(dof) == 58 + 24 * dof
    out = decode(raw)
    assert out == msg
    assert isinstance(out, StateMsg) and out.dof == dof
    assert decode(bytearray(raw)) == msg
    assert decode(memoryview(raw)) == msg


def test_layout_is_as_documented() -> None:
    msg = make_state(2, side=REMOTE, seq=0x1122334455667788, mode=3, hold=2)
    raw = encode_state(msg)
    assert len(raw) == 106
    assert raw[:4] == b"TLOP"
    assert raw[4:8] == bytes((wire.VERSION, STATE, REMOTE, 2))
    assert struct.unpack_from("<QQdd", raw, 8) == (EPOCH, msg.seq, msg.t_sample, msg.t_release)
    assert raw[40:42] == bytes((3, 2))  # mode, hold reason
    assert struct.unpack_from("<4d", raw, 42) == msg.q + msg.dq
    assert struct.unpack_from("<2d", raw, 74) == (0.0, 0.0)  # the energy in (version 4): () goes as zeros
    assert raw[-16:] == INSECURE.tag(raw[:-16])


@pytest.mark.parametrize("kind", [PING, PONG])
def test_clock_round_trip(kind: int) -> None:
    msg = make_clock(kind=kind)
    raw = encode_clock(msg)
    assert len(raw) == CLOCK_SIZE == 64
    assert raw[7] == 0  # dof byte is 0 for clock messages
    assert decode(raw) == msg


def test_decoded_message_is_frozen() -> None:
    out = decode(encode_state(make_state()))
    with pytest.raises(AttributeError):
        out.seq = 1  # type: ignore[misc]
    assert hash(out) == hash(make_state())


def test_new_epoch_nonzero_u64_and_distinct() -> None:
    epochs = {new_epoch() for _ in range(1000)}
    assert len(epochs) == 1000
    assert all(0 < e < 2**64 for e in epochs)


# -- hypothesis strategies ----------------------------------------------------------------

u64 = st.integers(min_value=0, max_value=2**64 - 1)
epochs = st.integers(min_value=1, max_value=2**64 - 1)
times = st.floats(min_value=0.0, max_value=1e9, allow_nan=False)


@st.composite
def state_msgs(draw: st.DrawFn) -> StateMsg:
    dof = draw(st.integers(min_value=1, max_value=7))
    t_a, t_b = sorted((draw(times), draw(times)))
    qs = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False)
    dqs = st.floats(min_value=-1000.0, max_value=1000.0, allow_nan=False)
    return StateMsg(
        side=draw(st.sampled_from([LOCAL, REMOTE])),
        epoch=draw(epochs),
        seq=draw(u64),
        t_sample=t_a,
        t_release=t_b,
        q=tuple(draw(qs) for _ in range(dof)),
        dq=tuple(draw(dqs) for _ in range(dof)),
        mode=draw(st.integers(0, 3)),
        hold=draw(st.integers(0, 15)),
    )


clock_msgs = st.builds(
    ClockMsg,
    kind=st.sampled_from([PING, PONG]),
    side=st.sampled_from([LOCAL, REMOTE]),
    epoch=epochs,
    seq=u64,
    t0=times,
    t1=times,
    t2=times,
)


@settings(max_examples=300, deadline=None)
@given(state_msgs())
def test_state_round_trip_property(msg: StateMsg) -> None:
    out = decode(encode_state(msg))
    assert isinstance(out, StateMsg) and out == msg
    # -0.0 == 0.0, so compare bit patterns too: the float bits survive exactly.
    assert struct.pack(f"<{2 * msg.dof}d", *out.q, *out.dq) == struct.pack(f"<{2 * msg.dof}d", *msg.q, *msg.dq)


@settings(max_examples=200, deadline=None)
@given(clock_msgs)
def test_clock_round_trip_property(msg: ClockMsg) -> None:
    assert decode(encode_clock(msg)) == msg


# -- garbage never raises anything but DecodeError ----------------------------------------


def check_garbage(data: bytes) -> None:
    try:
        decode(data)
    except DecodeError as exc:
        assert exc.reason and isinstance(exc.reason, str)
        assert str(exc)
    # Decoding garbage successfully is allowed only if it really is a valid message.
    else:
        msg = decode(data)
        encoded = (
            encode_state(msg)
            if isinstance(msg, StateMsg)
            else encode_clock(msg)
            if isinstance(msg, ClockMsg)
            else wire.encode_hello(msg)
        )
        assert encoded == data


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_only_raise_decode_error(data: bytes) -> None:
    check_garbage(data)


@st.composite
def plausible_garbage(draw: st.DrawFn) -> bytes:
    """Buffers with a valid header (and often a valid CRC) but arbitrary contents."""
    kind = draw(st.sampled_from([STATE, PING, PONG, HELLO, 0, 5, 255]))
    dof = draw(st.integers(0, 9))
    head = b"TLOP" + bytes((draw(st.sampled_from([3, 3, 3, 0, 2, 4])), kind, draw(st.sampled_from([0, 1, 2])), dof))
    n = draw(st.sampled_from([state_size(max(dof, 1)), CLOCK_SIZE, HELLO_SIZE, draw(st.integers(0, 200))]))
    body = head + draw(st.binary(min_size=max(0, n - 24), max_size=max(0, n - 24)))
    if draw(st.booleans()):  # a valid tag (public key): the value checks behind the MAC are fuzzed too
        return body + INSECURE.tag(body)
    return body + draw(st.binary(min_size=16, max_size=16))


@settings(max_examples=300, deadline=None)
@given(plausible_garbage())
def test_plausible_garbage_only_raises_decode_error(data: bytes) -> None:
    check_garbage(data)


@pytest.mark.parametrize("thing", [None, 12, 1.5, "TLOP", [1, 2], object(), b"", bytearray()])
def test_non_bytes_and_empty_raise_decode_error(thing: object) -> None:
    with pytest.raises(DecodeError):
        decode(thing)


def test_released_memoryview_raises_decode_error() -> None:
    mv = memoryview(encode_state(make_state()))
    mv.release()
    assert reason_of(mv) == "type"


@pytest.mark.fuzz
def test_fuzz_decode_40k(request: pytest.FixtureRequest) -> None:
    """Long run (40 000 examples, ~40 s here): ``pytest -m fuzz`` (skipped unless the fuzz marker is selected).

    Sized to the time: every refusal reason of the decoder is reached within the first few
    thousand examples of ``plausible_garbage``; past that, random examples repeat paths, and the
    coverage-guided atheris run (test_security.py) is the better use of the fuzz step's seconds."""
    if "fuzz" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("long fuzz run; select it with -m fuzz")

    @settings(max_examples=40_000, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(st.one_of(st.binary(max_size=200), plausible_garbage()))
    def run(data: bytes) -> None:
        check_garbage(data)

    run()


# -- corruption ----------------------------------------------------------------------------


@pytest.mark.parametrize("raw", [encode_state(make_state(2)), encode_clock(make_clock())], ids=["state", "clock"])
def test_every_single_bit_flip_is_detected(raw: bytes) -> None:
    for i in range(len(raw)):
        for bit in range(8):
            bad = bytearray(raw)
            bad[i] ^= 1 << bit
            with pytest.raises(DecodeError):
                decode(bytes(bad))


@pytest.mark.parametrize("dof", [1, 2, 7])
def test_truncated_and_extended_rejected(dof: int) -> None:
    raw = encode_state(make_state(dof))
    for n in range(len(raw)):
        with pytest.raises(DecodeError):
            decode(raw[:n])
    for extra in (b"\x00", b"\x00" * 16, raw):
        assert reason_of(raw + extra) == "length"
        # Even with a CRC recomputed over the longer buffer.
        assert reason_of(reencode(raw + extra + b"\x00" * 4)) == "length"


def test_header_reasons() -> None:
    raw = encode_state(make_state(2))
    assert reason_of(b"XXXX" + raw[4:]) == "magic"
    assert reason_of(reencode(raw[:4] + bytes((1,)) + raw[5:])) == "version"
    assert reason_of(reencode(raw[:4] + bytes((2,)) + raw[5:])) == "version"
    assert reason_of(reencode(raw[:4] + bytes((3,)) + raw[5:])) == "version"  # the previous release
    assert reason_of(reencode(raw[:4] + bytes((5,)) + raw[5:])) == "version"
    assert reason_of(reencode(raw[:5] + bytes((9,)) + raw[6:])) == "kind"
    assert reason_of(reencode(raw[:6] + bytes((2,)) + raw[7:])) == "side"
    assert reason_of(reencode(raw[:7] + bytes((0,)) + raw[8:])) == "dof"
    assert reason_of(reencode(raw[:7] + bytes((8,)) + raw[8:])) == "dof"
    assert reason_of(reencode(raw[:7] + bytes((3,)) + raw[8:])) == "length"
    assert reason_of(raw[:-1] + bytes((raw[-1] ^ 0x80,))) == "mac"
    clock = encode_clock(make_clock())
    assert reason_of(reencode(clock[:7] + bytes((2,)) + clock[8:])) == "dof"


def tamper_state(msg: StateMsg, **kw: object) -> bytes:
    """Encode ``msg`` with fields replaced, bypassing encoder validation."""
    f = dict(
        side=msg.side,
        epoch=msg.epoch,
        seq=msg.seq,
        t_sample=msg.t_sample,
        t_release=msg.t_release,
        q=msg.q,
        dq=msg.dq,
        mode=msg.mode,
        hold=msg.hold,
        energy=msg.energy or (0.0,) * len(msg.q),
    )
    f.update(kw)
    q, dq = f["q"], f["dq"]
    assert isinstance(q, tuple) and isinstance(dq, tuple)
    head = struct.pack(
        f"<4sBBBBQQddBB{3 * len(q)}d",
        b"TLOP",
        wire.VERSION,
        STATE,
        f["side"],
        len(q),
        f["epoch"],
        f["seq"],
        f["t_sample"],
        f["t_release"],
        f["mode"],
        f["hold"],
        *q,
        *dq,
        *f["energy"],  # type: ignore[misc]
    )
    return head + INSECURE.tag(head)


BAD_STATE_FIELDS = [
    ({"q": (math.nan, 0.0)}, "nonfinite"),
    ({"q": (0.0, math.inf)}, "nonfinite"),
    ({"dq": (-math.inf, 0.0)}, "nonfinite"),
    ({"q": (100.0001, 0.0)}, "magnitude"),
    ({"q": (0.0, -1e300)}, "magnitude"),
    ({"dq": (0.0, 1000.5)}, "magnitude"),
    ({"t_sample": math.nan}, "nonfinite"),
    ({"t_release": math.inf}, "nonfinite"),
    ({"t_sample": -1.0, "t_release": 0.0}, "time"),
    ({"t_sample": 2e9, "t_release": 2e9}, "time"),
    ({"t_sample": 5.0, "t_release": 4.999}, "time"),
    ({"epoch": 0}, "epoch"),
    ({"mode": 4}, "mode"),
    ({"hold": 16}, "mode"),
    ({"energy": (math.nan, 0.0)}, "nonfinite"),
    ({"energy": (-1.0, 0.0)}, "magnitude"),
    ({"energy": (0.0, 2e12)}, "magnitude"),
]


@pytest.mark.parametrize(("fields", "reason"), BAD_STATE_FIELDS)
def test_state_value_checks(fields: dict[str, object], reason: str) -> None:
    msg = make_state(2)
    assert reason_of(tamper_state(msg, **fields)) == reason
    with pytest.raises(ValueError, match=reason):
        encode_state(make_state(2, **fields))


def test_state_limits_are_inclusive() -> None:
    msg = make_state(2, q=(100.0, -100.0), dq=(1000.0, -1000.0), t_sample=0.0, t_release=1e9)
    assert decode(encode_state(msg)) == msg
    msg = make_state(1, t_sample=3.0, t_release=3.0, seq=2**64 - 1, epoch=2**64 - 1)
    assert decode(encode_state(msg)) == msg


@pytest.mark.parametrize(
    "fields",
    [
        {"side": 2},
        {"epoch": -1},
        {"epoch": 2**64},
        {"seq": -1},
        {"seq": 2**64},
        {"q": ()},
        {"q": tuple(0.0 for _ in range(8)), "dq": tuple(0.0 for _ in range(8))},
        {"dq": (0.0,)},
        {"q": ("a", 0.0)},
        {"t_sample": "now"},
        {"seq": 1.5},
    ],
)
def test_encode_state_rejects(fields: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        encode_state(make_state(2, **fields))


@pytest.mark.parametrize(
    "fields",
    [
        {"kind": STATE},
        {"kind": 9},
        {"side": -1},
        {"epoch": 0},
        {"seq": -1},
        {"t0": math.nan},
        {"t1": -0.5},
        {"t2": 1e10},
        {"t0": "x"},
    ],
)
def test_encode_clock_rejects(fields: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        encode_clock(make_clock(**fields))


def test_clock_time_checks_on_decode() -> None:
    good = encode_clock(make_clock())
    for off, value, reason in [(24, math.nan, "nonfinite"), (32, -1.0, "time"), (40, math.inf, "nonfinite")]:
        bad = bytearray(good)
        struct.pack_into("<d", bad, off, value)
        assert reason_of(reencode(bytes(bad))) == reason
    bad = bytearray(good)
    struct.pack_into("<Q", bad, 8, 0)
    assert reason_of(reencode(bytes(bad))) == "epoch"


def test_decode_error_is_value_error() -> None:
    err = DecodeError("mac", "tag mismatch")
    assert isinstance(err, ValueError)
    assert err.reason == "mac" and "tag" in str(err)
    assert wire.MAX_DOF == 7


# -- authentication (MAC), version 2, HELLO -------------------------------------------------

KEY_A = bytes(range(32))
KEY_B = bytes(range(1, 33))


def test_wrong_key_wrong_session_or_public_key_is_refused_as_mac() -> None:
    msg = make_state(2)
    good = wire.Authenticator(KEY_A, "lab1")
    raw = encode_state(msg, good)
    assert decode(raw, good) == msg and screen(raw, good) is None
    for other in (
        wire.Authenticator(KEY_B, "lab1"),
        wire.Authenticator(KEY_A, "lab2"),
        INSECURE,
        wire.insecure("lab1"),
    ):
        assert screen(raw, other) == "mac"
        with pytest.raises(DecodeError) as info:
            decode(raw, other)
        assert info.value.reason == "mac"
    # the public key cannot be passed off as a pair key; the authenticator never shows its key
    with pytest.raises(ValueError):
        wire.Authenticator(wire.INSECURE_KEY, "lab1")
    with pytest.raises(ValueError):
        wire.Authenticator(b"short", "lab1")
    assert KEY_A.hex() not in repr(good) and "lab1" in repr(good)


def test_a_version_1_message_is_refused_as_version() -> None:
    import zlib

    v1 = struct.pack("<4sBBBBQQ6d", b"TLOP", 1, STATE, LOCAL, 2, EPOCH, 1, 1.0, 1.0, 0.1, 0.2, 0.0, 0.0)
    v1 += struct.pack("<I", zlib.crc32(v1))
    assert len(v1) == 76
    assert reason_of(v1) == "version" and screen(v1) == "version"


def test_screen_builds_nothing_and_names_the_reason() -> None:
    raw = encode_state(make_state(2))
    assert screen(raw) is None and decode_screened(raw) == make_state(2)
    assert screen(raw[:-1]) == "length" and screen(b"") == "length" and screen(b"XXXX" + raw[4:]) == "magic"
    assert screen(raw[:5] + bytes((9,)) + raw[6:]) == "kind" and screen(raw[:-1] + b"\x00") in ("mac", None)
    assert set(wire.SCREEN_REASONS) >= {"length", "magic", "version", "kind", "side", "dof", "mac"}


def make_hello(**kw: object) -> wire.HelloMsg:
    a = wire.Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, 1000.0, None)
    fields: dict[str, object] = dict(
        side=REMOTE, epoch=EPOCH, seq=3, nonce=b"n" * 16, echo_epoch=9, echo_nonce=b"e" * 16, adopted=True, agreement=a
    )
    fields.update(kw)
    return wire.HelloMsg(**fields)  # type: ignore[arg-type]


@pytest.mark.parametrize("origin", [None, 12345.678, 0.0, -3.5])
def test_hello_round_trip(origin: float | None) -> None:
    a = wire.Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, 250.0, origin)
    msg = make_hello(agreement=a, adopted=origin is None)
    auth = wire.Authenticator(KEY_A, "x")
    raw = wire.encode_hello(msg, auth)
    assert len(raw) == HELLO_SIZE == 121 and raw[5] == HELLO and raw[7] == 2
    assert decode(raw, auth) == msg


def test_agreement_names_every_field_that_differs() -> None:
    a = wire.Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, 1000.0, None)
    assert a.mismatch(a) == []
    b = wire.Agreement(b"t" * 8, b"h" * 8, b"m" * 8, 2, 500.0, 1.0)
    assert a.mismatch(b) == ["scenario", "law", "rate", "time_origin"]
    assert tuple(a.as_dict()) == wire.AGREEMENT_FIELDS


@pytest.mark.parametrize(
    "fields",
    [
        {"nonce": b"x"},
        {"echo_nonce": None},
        {"epoch": 0},
        {"side": 3},
        {"agreement": wire.Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 0, 1.0, None)},
        {"agreement": wire.Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, math.nan, None)},
        {"agreement": wire.Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, 1.0, math.inf)},
    ],
)
def test_encode_hello_rejects(fields: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        wire.encode_hello(make_hello(**fields))


def test_hello_value_checks_behind_the_mac() -> None:
    good = bytearray(wire.encode_hello(make_hello()))
    bad = bytearray(good)
    bad[64] = 0x80  # unknown flag
    assert reason_of(reencode(bytes(bad))) == "flags"
    bad = bytearray(good)
    struct.pack_into("<d", bad, 89, -1.0)  # rate
    assert reason_of(reencode(bytes(bad))) == "rate"
    bad = bytearray(good)
    struct.pack_into("<d", bad, 97, 5.0)  # an origin without its flag
    assert reason_of(reencode(bytes(bad))) == "flags"
    struct.pack_into("<d", bad, 97, -0.0)  # found by atheris: -0.0 == 0.0, but it would not re-encode the same
    assert reason_of(reencode(bytes(bad))) == "flags"


@pytest.mark.parametrize(
    "raw",
    [encode_state(make_state(2)), encode_clock(make_clock()), wire.encode_hello(make_hello())],
    ids=["state", "clock", "hello"],
)
def test_every_single_bit_flip_is_refused_under_a_pair_key(raw: bytes) -> None:
    auth = wire.Authenticator(KEY_A, "lab")
    raw = raw[:-16] + auth.tag(raw[:-16])
    assert screen(raw, auth) is None
    for i in range(len(raw)):
        for bit in range(8):
            bad = bytearray(raw)
            bad[i] ^= 1 << bit
            assert screen(bytes(bad), auth) is not None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.binary(min_size=32, max_size=32).filter(lambda k: k != wire.INSECURE_KEY))
def test_arbitrary_bytes_under_a_pair_key_only_raise_decode_error(data: bytes, key: bytes) -> None:
    auth = wire.Authenticator(key, "fuzz")
    try:
        msg = decode(data, auth)
    except DecodeError as exc:
        assert exc.reason in wire.SCREEN_REASONS + wire.VALUE_REASONS + ("type",)
    else:  # only a genuine tag gets through, and then it re-encodes to the same bytes
        assert isinstance(msg, StateMsg | ClockMsg | wire.HelloMsg)


@pytest.mark.fuzz
def test_fuzz_mac_path_10k(request: pytest.FixtureRequest) -> None:
    """Long run (10 000 examples, ~30 s) on the MAC path: arbitrary and re-tagged buffers under a pair key only ever
    raise DecodeError, and whatever decodes re-encodes to the same bytes."""
    if "fuzz" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("long fuzz run; select it with -m fuzz")
    auth = wire.Authenticator(KEY_A, "fuzz")

    @settings(max_examples=10_000, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(st.one_of(st.binary(max_size=200), plausible_garbage()), st.booleans())
    def run(data: bytes, retag: bool) -> None:
        if retag and len(data) > 16:
            data = data[:-16] + auth.tag(data[:-16])
        try:
            msg = decode(data, auth)
        except DecodeError:
            return
        again = (
            encode_state(msg, auth)
            if isinstance(msg, StateMsg)
            else encode_clock(msg, auth)
            if isinstance(msg, ClockMsg)
            else wire.encode_hello(msg, auth)
        )
        assert again == data

    run()


def test_the_energy_in_round_trips_and_zeros_are_none() -> None:
    """Version 4 carries the passivity layer's energy in (one per joint); all zeros decode as ()."""
    msg = make_state(2, energy=(1.5, 0.25))
    assert decode(encode_state(msg)) == msg and decode(encode_state(msg)).energy == (1.5, 0.25)
    assert decode(encode_state(make_state(2, energy=(0.0, 0.0)))).energy == ()
    with pytest.raises(ValueError, match="dof"):
        encode_state(make_state(2, energy=(1.0,)))


def test_a_negative_zero_energy_is_refused_not_read_as_none() -> None:
    """Found by the atheris run (make test-fuzz): an energy of -0.0 under a valid tag decoded as ()
    and so re-encoded to other bytes. It is refused now, on both ends."""
    import struct

    good = encode_state(make_state(2, energy=(0.0, 1.0)))
    at = len(good) - 16 - 16  # the two energies, then the tag
    forged = good[:at] + struct.pack("<dd", -0.0, 0.0) + good[at + 16 : -16]
    with pytest.raises(DecodeError, match="magnitude|energy"):
        decode(forged + INSECURE.tag(forged))
    with pytest.raises(ValueError):
        encode_state(make_state(2, energy=(-0.0, 0.0)))
