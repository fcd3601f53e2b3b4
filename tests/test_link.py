"""Tests for teleop.shared.protocol.link: receiver bookkeeping and the stream derivative."""

from __future__ import annotations

import math
import random
from collections import deque

import pytest
from teleop.shared.protocol.link import MAX_SEQ_JUMP, LinkReceiver, StreamDerivative, _slope, _slope2
from teleop.shared.protocol.wire import REMOTE, StateMsg

A = 0xAAAA
B = 0xBBBB


def msg(seq: int, epoch: int = A, q: tuple[float, ...] = (0.0, 0.0)) -> StateMsg:
    t = 1.0 + seq * 1e-3
    return StateMsg(REMOTE, epoch, seq, t, t, q, (0.0,) * len(q))


def feed(rx: LinkReceiver, seqs: list[int], epoch: int = A) -> list[bool]:
    return [rx.offer(msg(s, epoch), t_recv=float(i)) for i, s in enumerate(seqs)]


# -- LinkReceiver: handcrafted sequences ----------------------------------------------------


def test_empty_receiver() -> None:
    rx = LinkReceiver()
    assert rx.newest is None and rx.epoch is None
    assert rx.age(5.0) == math.inf
    assert math.isnan(rx.newest_recv_time)
    assert rx.stats() == {
        "received": 0,
        "lost": 0,
        "duplicates": 0,
        "reordered": 0,
        "too_old": 0,
        "suspicious": 0,
        "rejected": 0,
        "stale_epoch": 0,
        "new_sessions": 0,
        "sessions": 0,
        "rejected_by_reason": {},
    }


def test_in_order_stream() -> None:
    rx = LinkReceiver()
    assert feed(rx, [0, 1, 2, 3]) == [True] * 4
    assert rx.newest == msg(3)
    assert rx.newest_recv_time == 3.0
    assert rx.age(3.25) == pytest.approx(0.25)
    s = rx.stats()
    assert (s["received"], s["lost"], s["duplicates"], s["reordered"]) == (4, 0, 0, 0)
    assert s["sessions"] == 1 and s["new_sessions"] == 0


def test_gap_duplicates_and_reorder_filling_gaps() -> None:
    rx = LinkReceiver()
    assert feed(rx, [0, 1, 2, 5]) == [True] * 4
    assert rx.lost == 2  # 3 and 4 missing
    assert not rx.offer(msg(3), 10.0)  # late: reordered, fills a gap
    assert (rx.lost, rx.reordered, rx.duplicates) == (1, 1, 0)
    assert not rx.offer(msg(3), 11.0)  # already seen: duplicate of an older one
    assert not rx.offer(msg(5), 12.0)  # equal to newest: duplicate
    assert not rx.offer(msg(0), 13.0)  # seen long ago: duplicate
    assert (rx.lost, rx.reordered, rx.duplicates) == (1, 1, 3)
    assert not rx.offer(msg(4), 14.0)
    assert (rx.lost, rx.reordered) == (0, 2)
    assert rx.newest == msg(5) and rx.newest_recv_time == 3.0
    assert rx.offer(msg(6), 15.0)
    assert rx.stats()["received"] == 10


def test_session_starting_late_counts_no_loss_before_it() -> None:
    rx = LinkReceiver()
    assert feed(rx, [1000, 1001]) == [True, True]
    assert rx.lost == 0
    # A late message from before the first one extends the session's range downwards.
    assert not rx.offer(msg(997), 5.0)
    assert (rx.lost, rx.reordered) == (2, 1)  # 998, 999 now known to be missing
    assert not rx.offer(msg(999), 6.0)
    assert rx.lost == 1
    assert not rx.offer(msg(997), 7.0)
    assert rx.duplicates == 1


def test_too_old_for_window() -> None:
    rx = LinkReceiver(window=8)
    feed(rx, [0, 20])
    assert rx.lost == 19
    assert not rx.offer(msg(1), 5.0)  # 19 below newest: outside the window
    assert (rx.reordered, rx.too_old, rx.lost) == (1, 1, 19)
    assert not rx.offer(msg(13), 6.0)  # 7 below newest: inside, fills a gap
    assert (rx.reordered, rx.too_old, rx.lost) == (2, 1, 18)


def test_a_huge_sequence_jump_is_suspicious_and_moves_nothing() -> None:
    """The replay window is (top - W, top + J]: seq + 1000 or 2**64 - 1 right after a genuine
    sample is refused, counted, and neither moves the window nor inflates ``lost``."""
    rx = LinkReceiver()
    feed(rx, [0, 1])
    for seq in (2**63, 2**64 - 1, 1 + 1000, 1 + MAX_SEQ_JUMP + 1):
        assert not rx.offer(msg(seq), 1.0)
    assert rx.suspicious == 4 and rx.lost == 0 and rx.newest == msg(1) and rx.stats()["suspicious"] == 4
    assert rx.offer(msg(2), 1.001) and rx.offer(msg(2 + MAX_SEQ_JUMP), 1.001)  # within J: taken
    assert rx.lost == MAX_SEQ_JUMP - 1


def test_the_allowed_jump_grows_with_time_so_an_outage_never_locks_out() -> None:
    """A genuine sender that was cut off for 2 s comes back 2000 sequence numbers on: taken."""
    rx = LinkReceiver()
    feed(rx, [0, 1])  # received at 0.0 and 1.0 s
    assert rx.offer(msg(2001), 1.0 + 2.0) and rx.lost == 1999 and rx.suspicious == 0
    assert not rx.offer(msg(2001 + 30_000), 3.001) and rx.suspicious == 1  # 30 000 in 1 ms: no
    bounded = LinkReceiver(max_jump=4, max_seq_rate=0.0)
    feed(bounded, [0])
    assert not bounded.offer(msg(6), 100.0) and bounded.offer(msg(4), 100.0)


def test_new_session_and_stale_epoch() -> None:
    rx = LinkReceiver()
    assert rx.offer(msg(0, A), 0.0) and rx.session_changed
    assert rx.offer(msg(2, A), 1.0) and not rx.session_changed
    assert rx.lost == 1
    # The peer restarts: new epoch, sequence starts over.
    assert rx.offer(msg(0, B), 2.0)
    assert rx.session_changed and rx.epoch == B and rx.newest == msg(0, B)
    assert (rx.new_sessions, rx.sessions) == (1, 2)
    # A straggler of the old incarnation is stale, whatever its sequence number.
    assert not rx.offer(msg(3, A), 3.0)
    assert not rx.session_changed
    assert rx.stale_epoch == 1
    assert rx.newest == msg(0, B)
    # Bookkeeping restarted for B; loss of A stays counted.
    assert feed(rx, [1, 4], B) == [True, True]
    assert rx.lost == 1 + 2
    assert rx.duplicates == 0 and rx.reordered == 0
    s = rx.stats()
    assert (s["stale_epoch"], s["new_sessions"], s["received"]) == (1, 1, 6)


def test_epoch_memory_is_bounded() -> None:
    rx = LinkReceiver(epoch_memory=2)
    for e in (1, 2, 3, 4):
        assert rx.offer(msg(0, e), float(e))
    assert not rx.offer(msg(1, 3), 5.0) and rx.stale_epoch == 1
    assert not rx.offer(msg(1, 2), 6.0) and rx.stale_epoch == 2
    # Epoch 1 was forgotten: it would be taken as a new session.
    assert rx.offer(msg(1, 1), 7.0) and rx.new_sessions == 4


def test_reject_counts_by_reason() -> None:
    rx = LinkReceiver()
    for r in ("crc", "crc", "length"):
        rx.reject(r)
    s = rx.stats()
    assert s["rejected"] == 3
    assert s["rejected_by_reason"] == {"crc": 2, "length": 1}
    s["rejected_by_reason"]["crc"] = 99  # a copy
    assert rx.rejected_by_reason["crc"] == 2


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        LinkReceiver(window=0)
    with pytest.raises(ValueError):
        LinkReceiver(epoch_memory=0)


# -- LinkReceiver: random stream ------------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2])
def test_random_reorder_duplication_and_loss(seed: int) -> None:
    rng = random.Random(seed)
    n = 100_000
    dropped = {s for s in range(1, n - 1) if rng.random() < 0.03}
    # Delivery order: each copy gets a key; 20% of them are late by 1-50 positions and 5% of
    # the messages are delivered twice (the copy up to 50 positions late).
    events: list[tuple[float, int]] = []
    for s in range(n):
        if s in dropped:
            continue
        late = rng.randint(1, 50) if rng.random() < 0.2 else 0
        events.append((s + late + rng.random() * 0.5, s))
        if rng.random() < 0.05:
            events.append((s + rng.randint(0, 50) + rng.random() * 0.5, s))
    events.sort()
    rx = LinkReceiver()
    accepted = []
    for i, (_, s) in enumerate(events):
        if rx.offer(msg(s), float(i)):
            accepted.append(s)
    delivered = [s for _, s in events]
    unique = set(delivered)
    st = rx.stats()
    assert st["lost"] == len(dropped) == n - len(unique)
    assert st["received"] == len(delivered)
    assert st["duplicates"] == len(delivered) - len(unique)
    assert st["reordered"] + len(accepted) == len(unique)
    assert st["reordered"] > 0.1 * n and st["duplicates"] > 0.03 * n
    assert st["too_old"] == 0
    # Accepted messages are strictly increasing: never out of order, never a duplicate.
    assert all(b > a for a, b in zip(accepted, accepted[1:], strict=False))
    assert accepted[-1] == n - 1 and rx.newest == msg(n - 1)


# -- StreamDerivative -------------------------------------------------------------------------


def jittered_times(n: int, *, seed: int, t0: float = 1000.0, jitter: float = 0.3e-3) -> list[float]:
    rng = random.Random(seed)
    return [t0 + k * 1e-3 + rng.uniform(-jitter, jitter) for k in range(n)]


def lag_s(d: StreamDerivative) -> float:
    """The estimator's lag: newest sample time minus the window's centroid time [s]."""
    return d._ts[-1] - sum(d._ts) / len(d._ts)


def test_single_sample_gives_zero() -> None:
    d = StreamDerivative()
    assert d.value == ()
    assert d.update(1.0, (0.5, 0.25)) == (0.0, 0.0)
    assert d.value == (0.0, 0.0) and lag_s(d) == 0.0


@pytest.mark.parametrize("dof", [1, 2, 3])
@pytest.mark.parametrize("tau_s", [0.0, 0.01])
def test_ramp_is_exact(dof: int, tau_s: float) -> None:
    rates = (2.0, -0.5, 7.25)[:dof]
    d = StreamDerivative(window_s=0.005, tau_s=tau_s)
    for i, t in enumerate(jittered_times(300, seed=3)):
        est = d.update(t, tuple(1.0 + r * (t - 1000.0) for r in rates))
        if i >= 1:
            assert est == pytest.approx(rates, rel=1e-6, abs=1e-9)


def test_sine_with_jittered_sample_times() -> None:
    amp, f = 1.2, 1.0
    w = 2.0 * math.pi * f
    d = StreamDerivative(window_s=0.005)
    worst = worst_centroid = 0.0
    for i, t in enumerate(jittered_times(3000, seed=4)):
        est = d.update(t, (amp * math.sin(w * t), -amp * math.cos(w * t)))
        if i < 10:
            continue
        true = (amp * w * math.cos(w * t), amp * w * math.sin(w * t))
        worst = max(worst, *(abs(e - x) for e, x in zip(est, true, strict=True)))
        tc = t - lag_s(d)
        at_centroid = (amp * w * math.cos(w * tc), amp * w * math.sin(w * tc))
        worst_centroid = max(worst_centroid, *(abs(e - x) for e, x in zip(est, at_centroid, strict=True)))
    assert worst <= 0.02 * amp * w  # within 2% of the derivative's amplitude
    # The estimate is the derivative at the centroid time, up to a term from the skew of the
    # jittered sample times (q'' * skew, ~0.2% here).
    assert worst_centroid <= 5e-3 * amp * w
    assert worst_centroid < 0.25 * worst
    assert 0.0015 < lag_s(d) < 0.0035


def test_window_keeps_samples_within_window_s() -> None:
    d = StreamDerivative(window_s=0.005)
    for k in range(20):
        d.update(k * 1e-3, (float(k),))
    assert len(d._ts) == 6  # t - 5 ms ... t, both ends included
    assert lag_s(d) == pytest.approx(0.0025)


def test_gap_falls_back_to_two_point_difference() -> None:
    d = StreamDerivative(window_s=0.005)
    d.update(0.000, (0.0, 1.0))
    d.update(0.001, (0.001, 1.0))
    est = d.update(0.101, (0.301, 0.0))
    assert est == pytest.approx((3.0, -10.0))
    assert lag_s(d) == pytest.approx(0.05)


def test_repeated_time_replaces_and_older_time_resets() -> None:
    d = StreamDerivative()
    d.update(0.0, (0.0,))
    d.update(0.001, (5.0,))
    assert d.update(0.001, (0.002,)) == pytest.approx((2.0,))
    assert d.update(0.0005, (1.0,)) == (0.0,)  # went back in time: history reset
    assert d.update(0.0015, (2.0,)) == pytest.approx((1000.0,))
    assert d.update(0.0025, (0.0, 0.0)) == (0.0, 0.0)  # dof changed: reset
    d.reset()
    assert d.value == ()


def test_low_pass_reduces_noise() -> None:
    rng = random.Random(5)
    raw_d = StreamDerivative(window_s=0.005)
    lp_d = StreamDerivative(window_s=0.005, tau_s=0.02)
    raw_err, lp_err = [], []
    for k in range(2000):
        t = k * 1e-3
        q = (0.5 * t + rng.gauss(0.0, 1e-5),)
        r = raw_d.update(t, q)[0]
        f = lp_d.update(t, q)[0]
        if k > 200:
            raw_err.append((r - 0.5) ** 2)
            lp_err.append((f - 0.5) ** 2)
    assert sum(lp_err) < 0.3 * sum(raw_err)


def test_unrolled_slope_matches_generic() -> None:
    rng = random.Random(6)
    for _ in range(100):
        m = rng.randint(3, 10)
        ts = deque(sorted(rng.uniform(0.0, 1e3) for _ in range(m)))
        qs = deque((rng.uniform(-100, 100), rng.uniform(-100, 100)) for _ in range(m))
        assert _slope2(ts, qs) == pytest.approx(_slope(ts, qs), rel=1e-9, abs=1e-9)


def test_derivative_bad_arguments() -> None:
    for kw in ({"window_s": -1.0}, {"tau_s": -0.1}, {"window_s": math.nan}, {"tau_s": math.inf}, {"max_samples": 1}):
        with pytest.raises(ValueError):
            StreamDerivative(**kw)  # type: ignore[arg-type]
