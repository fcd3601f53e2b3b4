"""Receiver bookkeeping for the peer's state stream, sans-I/O, once per received message:
:class:`LinkReceiver` picks the newest usable sample and counts loss, duplicates, reordering and
stale sessions; :class:`StreamDerivative` estimates d/dt of the peer's position (the stations
exchange positions only). Times are arguments [s, on the caller's clock].
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from teleop.shared.protocol.wire import StateMsg

SEQ_WINDOW = 1024
"""How many sequence numbers below the newest are remembered to tell late from duplicate."""

EPOCH_MEMORY = 16
"""How many past epochs are remembered as stale (older ones would count as new sessions)."""

MAX_SEQ_JUMP = 256
"""The largest sequence jump accepted right after the newest sample (J of the replay window)."""

MAX_SEQ_RATE_HZ = 10_000.0
"""The jump allowed grows by this many sequence numbers per second since the newest sample
arrived (the highest tick rate a station accepts): a genuine sender after an outage is never
locked out, a forged ``seq + 1000`` or ``2**64 - 1`` right after a genuine one is refused."""


class LinkReceiver:
    """Newest-by-sequence selection and link statistics for one incoming stream.

    Per offered (decoded, validated) message:

    * The first message, or an unseen epoch (the peer restarted: ``new_sessions``), starts a
      *session*: it is accepted and the sequence bookkeeping restarts from it. (The daemon lets
      through only the epoch proven in the handshake, :mod:`teleop.shared.protocol.handshake`.)
    * Same epoch, ``seq`` in ``(top, top + J]`` with ``J = max_jump + max_seq_rate * (t_recv -
      newest_recv_time)``: accepted as :attr:`newest`, a gap adds to ``lost``; a larger jump is
      ``suspicious``, dropped, and moves nothing.
    * Same epoch, ``seq`` already seen: ``duplicates``; lower and unseen: ``reordered``, never
      used, and ``lost`` takes back the gap it fills (``lost`` counts the sequence numbers of
      ``[lowest seen, newest]`` that never arrived); older than ``window`` below the newest:
      also ``too_old``, ``lost`` unchanged.
    * A previous epoch (up to ``epoch_memory`` remembered): ``stale_epoch``, never used.

    After each :meth:`offer`, :attr:`session_changed` says whether that message started a
    session (re-arm what depends on the peer's history). Counters (:meth:`stats`) are
    cumulative over sessions; ``rejected`` counts the buffers that failed to decode (:meth:`reject`).
    """

    __slots__ = (
        "_window",
        "_wmask",
        "_epoch_memory",
        "_epochs",
        "epoch",
        "_top",
        "_base",
        "_mask",
        "newest",
        "newest_recv_time",
        "_lost_closed",
        "_lost",
        "session_changed",
        "sessions",
        "received",
        "duplicates",
        "reordered",
        "too_old",
        "stale_epoch",
        "new_sessions",
        "rejected",
        "rejected_by_reason",
        "_max_jump",
        "_jump_rate",
        "suspicious",
    )

    def __init__(self, *, window: int = SEQ_WINDOW, epoch_memory: int = EPOCH_MEMORY,
                 max_jump: int = MAX_SEQ_JUMP, max_seq_rate: float = MAX_SEQ_RATE_HZ) -> None:  # fmt: skip
        """
        Args:
            window: number of sequence numbers below the newest remembered (>= 1).
            epoch_memory: number of past epochs remembered as stale (>= 1).
            max_jump: largest sequence jump accepted at once (>= 1).
            max_seq_rate: growth of the allowed jump per second since the newest (>= 0).
        """
        if window < 1 or epoch_memory < 1 or max_jump < 1 or not max_seq_rate >= 0.0:
            raise ValueError("window, epoch_memory and max_jump must be >= 1, max_seq_rate >= 0")
        self._max_jump = max_jump
        self._jump_rate = float(max_seq_rate)
        self.suspicious = 0
        self._window = window
        self._wmask = (1 << window) - 1  # bit i set <=> seq (newest - i) was received
        self._epoch_memory = epoch_memory
        self._epochs: dict[int, None] = {}  # insertion-ordered set of epochs seen
        self.epoch: int | None = None  # the current session's, None before the first message
        self._top = 0  # newest seq of the current session
        self._base = 0  # lowest seq seen in the current session
        self._mask = 0
        self.newest: StateMsg | None = None  # the newest accepted message of the current session
        self.newest_recv_time = math.nan  # its receive time [s, receiver clock]
        self._lost_closed = 0  # loss of finished sessions
        self._lost = 0  # loss of the current session
        self.session_changed = False
        self.sessions = 0
        self.received = 0
        self.duplicates = 0
        self.reordered = 0
        self.too_old = 0
        self.stale_epoch = 0
        self.new_sessions = 0
        self.rejected = 0
        self.rejected_by_reason: dict[str, int] = {}

    # -- input ------------------------------------------------------------------------------

    def offer(self, msg: StateMsg, t_recv: float) -> bool:
        """Account for one decoded message received at ``t_recv`` [s, receiver clock].

        Returns:
            True if ``msg`` is now :attr:`newest` (the sample to use), False if it was
            counted and dropped (duplicate, reordered, stale epoch).
        """
        self.received += 1
        seq = msg.seq
        if msg.epoch == self.epoch:
            self.session_changed = False
            top = self._top
            if seq > top:
                d = seq - top
                if d > self._max_jump and d > self._max_jump + self._jump_rate * (t_recv - self.newest_recv_time):
                    self.suspicious += 1
                    return False
                self._lost += d - 1
                self._mask = ((self._mask << d) | 1) & self._wmask if d < self._window else 1
                self._top = seq
                self.newest = msg
                self.newest_recv_time = t_recv
                return True
            d = top - seq
            if d >= self._window:
                self.reordered += 1
                self.too_old += 1
                return False
            bit = 1 << d
            if self._mask & bit:
                self.duplicates += 1
                return False
            self._mask |= bit
            self.reordered += 1
            if seq >= self._base:
                self._lost -= 1
            else:
                self._lost += self._base - seq - 1
                self._base = seq
            return False
        return self._other_epoch(msg, t_recv)

    def _other_epoch(self, msg: StateMsg, t_recv: float) -> bool:
        epoch = msg.epoch
        if epoch in self._epochs:
            self.session_changed = False
            self.stale_epoch += 1
            return False
        if self.epoch is not None:
            self.new_sessions += 1
        self.sessions += 1
        self.session_changed = True
        self._epochs[epoch] = None
        while len(self._epochs) > self._epoch_memory + 1:  # + 1: the current one
            del self._epochs[next(iter(self._epochs))]
        self.epoch = epoch
        self._lost_closed += self._lost
        self._lost = 0
        self._top = self._base = msg.seq
        self._mask = 1
        self.newest = msg
        self.newest_recv_time = t_recv
        return True

    def reject(self, reason: str) -> None:
        """Count a buffer that failed to decode (``reason``: a DecodeError reason code)."""
        self.rejected += 1
        self.rejected_by_reason[reason] = self.rejected_by_reason.get(reason, 0) + 1

    # -- output -----------------------------------------------------------------------------

    @property
    def lost(self) -> int:
        """Sequence numbers never received (so far), summed over all sessions."""
        return self._lost_closed + self._lost

    def age(self, t: float) -> float:
        """Time since :attr:`newest` was received, ``t - newest_recv_time`` [s].

        ``math.inf`` before the first message (so a watchdog ``age(t) > limit`` trips).
        """
        if self.newest is None:
            return math.inf
        return t - self.newest_recv_time

    def stats(self) -> dict[str, Any]:
        """Counters: received, lost, duplicates, reordered, too_old, suspicious, rejected,
        stale_epoch, new_sessions, sessions, rejected_by_reason (a copy)."""
        return {
            "received": self.received,
            "lost": self.lost,
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "too_old": self.too_old,
            "suspicious": self.suspicious,
            "rejected": self.rejected,
            "stale_epoch": self.stale_epoch,
            "new_sessions": self.new_sessions,
            "sessions": self.sessions,
            "rejected_by_reason": dict(self.rejected_by_reason),
        }


class StreamDerivative:
    """Derivative of the peer's position estimated from the received sample stream.

    The least-squares slope of ``q_j(t)`` over the samples whose sender time lies within
    ``window_s`` of the newest (both ends included), per joint: exact for a ramp, for a smooth
    signal the derivative at the window's centroid time (a lag of about ``window_s / 2``). The
    last two samples are always kept (a gap falls back to the two-point difference); a single
    sample gives zero. ``tau_s > 0`` low-passes the slope: ``y += (1 - exp(-dt / tau_s)) *
    (slope - y)`` over sender time.

    Times are the sender's ``t_sample`` [s]: the ``1 - dT/dt`` factor of the delayed position's
    derivative is neglected here (``derivative_time = "receiver"`` in
    :mod:`teleop.shared.core.coupling` multiplies it back in). Feed accepted samples in
    sender-time order; a repeated time replaces the previous sample, an older one or another
    number of joints resets the history (call :meth:`reset` on a new session).
    """

    __slots__ = ("window_s", "tau_s", "max_samples", "_ts", "_qs", "value", "_span", "_filtered")

    def __init__(self, window_s: float = 0.005, tau_s: float = 0.0, *, max_samples: int = 64) -> None:
        """
        Args:
            window_s: fit window over sender time [s], >= 0.
            tau_s: low-pass time constant [s], >= 0 (0: no filter).
            max_samples: most samples kept in the window (bounds the cost), >= 2.
        """
        if not (window_s >= 0.0 and tau_s >= 0.0 and math.isfinite(window_s + tau_s)):
            raise ValueError("window_s and tau_s must be finite and >= 0")
        if max_samples < 2:
            raise ValueError("max_samples must be >= 2")
        self.window_s = float(window_s)
        self.tau_s = float(tau_s)
        self.max_samples = max_samples
        # Tolerance so that samples exactly window_s apart on a float grid are kept.
        self._span = self.window_s * (1.0 + 1e-9) + 1e-12
        self._ts: deque[float] = deque()
        self._qs: deque[tuple[float, ...]] = deque()
        self.value: tuple[float, ...] = ()  # the latest estimate [rad/s per joint], () before the first sample
        self._filtered = False  # the low-pass holds a slope estimate (not the initial zeros)

    def reset(self) -> None:
        """Forget the history (e.g. on a new session)."""
        self._ts.clear()
        self._qs.clear()
        self.value = ()
        self._filtered = False

    def update(self, t_sample: float, q: tuple[float, ...]) -> tuple[float, ...]:
        """Add the sample ``q`` [rad] taken at sender time ``t_sample`` [s].

        Returns:
            The derivative estimate [rad/s], one float per joint (zeros for the first
            sample of a history; the low-pass, if any, starts at the first slope).
        """
        ts = self._ts
        qs = self._qs
        if ts:
            last = ts[-1]
            if t_sample <= last or len(q) != len(qs[-1]):
                if t_sample == last and len(q) == len(qs[-1]):
                    ts.pop()
                    qs.pop()
                else:
                    self.reset()
        ts.append(t_sample)
        qs.append(q)
        n = len(ts)
        if n == 1:
            self.value = (0.0,) * len(q)
            return self.value
        lo = t_sample - self._span
        while n > 2 and (ts[0] < lo or n > self.max_samples):
            ts.popleft()
            qs.popleft()
            n -= 1
        if n == 2:
            t0 = ts[0]
            inv = 1.0 / (t_sample - t0)
            raw = tuple([(b - a) * inv for a, b in zip(qs[0], q, strict=True)])
        else:
            raw = _slope2(ts, qs) if len(q) == 2 else _slope(ts, qs)
        if self.tau_s > 0.0:
            if self._filtered:  # else: the filter starts at the first slope estimate
                a = 1.0 - math.exp((ts[-2] - t_sample) / self.tau_s)
                raw = tuple([y + a * (x - y) for x, y in zip(raw, self.value, strict=True)])
            self._filtered = True
        self.value = raw
        return raw


def _slope(ts: deque[float], qs: deque[tuple[float, ...]]) -> tuple[float, ...]:
    """Least-squares slope [rad/s] of each joint over the samples (>= 2 distinct times). Plain
    left-to-right sums, as the compiled kernel adds them (the builtin ``sum`` of floats is
    compensated from Python 3.12 on, which would part the two by up to ~1e-3 rad/s)."""
    t_new = ts[-1]
    n = len(qs[0])
    su = suu = 0.0
    sq = [0.0] * n
    suq = [0.0] * n
    for t, q in zip(ts, qs, strict=True):
        u = t - t_new  # relative to the newest: small, no cancellation
        su += u
        suu += u * u
        for j in range(n):
            sq[j] += q[j]
            suq[j] += u * q[j]
    mu = su / len(ts)
    inv = 1.0 / (suu - su * mu)
    # sum((u - mu) * q) = sum(u * q) - mu * sum(q)
    return tuple([(suq[j] - mu * sq[j]) * inv for j in range(n)])


def _slope2(ts: deque[float], qs: deque[tuple[float, ...]]) -> tuple[float, ...]:
    """:func:`_slope` unrolled for two joints (the project's arms), ~2x faster."""
    t_new = ts[-1]
    su = suu = sa = sb = sua = sub = 0.0
    for t, (a, b) in zip(ts, qs, strict=True):
        u = t - t_new
        su += u
        suu += u * u
        sa += a
        sb += b
        sua += u * a
        sub += u * b
    mu = su / len(ts)
    inv = 1.0 / (suu - su * mu)
    return ((sua - mu * sa) * inv, (sub - mu * sb) * inv)
