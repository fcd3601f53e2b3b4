"""Who the peer is, proven under the pair key; what both must agree on; a clock exchange tied
to its questions. Sans-I/O: no clock reads, no sockets, times passed in (seconds).
docs/SECURITY.md tells the threats and the measures.

:class:`Handshake`: a station adopts the peer's epoch only when an authentic HELLO of that
epoch echoes this station's own epoch and nonce (its sender holds the key *now* and heard this
process) and agrees on every field of the :class:`~teleop.shared.protocol.wire.Agreement` (else the
differing fields are named in :attr:`Handshake.mismatch`). Only such *proven* HELLOs count for the
agreement and its failure: one that does not echo us (a first beacon, or a replay of another run)
changes neither, and is answered once per epoch at most. A HELLO's counter is its sender's wall
clock (us): one sent before this process started (``not_before_us``, its start less the clocks'
skew) that does not echo us is of an earlier run, dropped unanswered (``old``); one that echoes
us is of this run whatever the clocks say, so a peer whose wall clock is behind is still adopted. A restarted peer is adopted only by the
same proof; the epoch it replaces is stale for good. A's beacon -> B answers, echoing A's nonce ->
A adopts B and answers -> B adopts A. On adoption both derive the per-run key from both epochs and
nonces (:meth:`~teleop.shared.protocol.wire.Authenticator.for_run`, :attr:`SessionView.run_auth`).
Answers are rate limited; a HELLO whose counter is not above the last one of its epoch is a replay,
dropped unanswered.

:class:`ClockExchange`: a PONG is used only if it echoes this station's epoch and the ``seq``
and ``t0`` of a PING still waiting; PINGs are answered only for the adopted peer epoch, with a
``seq`` above the last one answered, at most ``answer_rate_hz`` per second.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from teleop.shared.protocol.wire import (
    LOCAL,
    NONCE_SIZE,
    PING,
    PONG,
    Agreement,
    Authenticator,
    ClockMsg,
    HelloMsg,
    new_nonce,
)

NO_NONCE = bytes(NONCE_SIZE)


def _digest(data: bytes) -> bytes:
    return hashlib.blake2b(data, digest_size=8, person=b"teleop-agree").digest()


def agreement_for(scenario: Any, *, rate_hz: float, time_origin: float | None) -> Agreement:
    """The :class:`~teleop.shared.protocol.wire.Agreement` of a station running ``scenario``.

    Args:
        scenario: a parsed :class:`teleop.shared.core.scenario.Scenario`.
        rate_hz: the tick rate [Hz] (after ``--rate`` / ``--station-config``).
        time_origin: the agreed start ``--start-at`` [s, monotonic clock], or None.
    """
    try:
        content = Path(scenario.path).read_bytes()
    except OSError:  # a scenario built in memory: its name stands for its content
        content = scenario.name.encode()
    law = json.dumps({"law": scenario.law, "gains": scenario.gains.get(scenario.law, {})}, sort_keys=True, default=str)
    return Agreement(
        scenario=_digest(scenario.name.encode()),
        scenario_hash=_digest(content),
        law=_digest(law.encode()),
        dof=scenario.dof,
        rate_hz=float(rate_hz),
        time_origin=None if time_origin is None else float(time_origin),
    )


def describe_agreement(scenario: Any, *, rate_hz: float, time_origin: float | None) -> dict[str, Any]:
    """Readable values behind :func:`agreement_for` (for logs and summaries)."""
    return {"scenario": scenario.name, "law": scenario.law, "dof": scenario.dof, "rate": float(rate_hz),
            "time_origin": time_origin}  # fmt: skip


class TokenBucket:
    """At most ``rate_hz`` events per second on average, ``burst`` at once (times in s)."""

    __slots__ = ("rate", "burst", "_tokens", "_t")

    def __init__(self, rate_hz: float, burst: float) -> None:
        if not (rate_hz > 0.0 and burst >= 1.0):
            raise ValueError("rate_hz must be > 0 and burst >= 1")
        self.rate = float(rate_hz)
        self.burst = float(burst)
        self._tokens = float(burst)
        self._t: float | None = None

    def take(self, t: float) -> bool:
        """Spend one token at time ``t`` if there is one."""
        if self._t is not None and t > self._t:
            self._tokens = min(self.burst, self._tokens + (t - self._t) * self.rate)
        self._t = t if self._t is None or t > self._t else self._t
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


@dataclass(frozen=True, slots=True)
class SessionView:
    """What the handshake has established, published as one immutable object."""

    peer_epoch: int = 0  # the peer's adopted epoch (0: none yet); only its states are let through
    stale: frozenset[int] = field(default_factory=frozenset)  # the peer's replaced epochs: never again
    run_auth: Authenticator | None = None  # this run's key (states, PING, PONG); None before adoption


HANDSHAKE_COUNTERS = (
    "received",
    "old",
    "unproven",
    "adopted",
    "replaced",
    "stale",
    "replayed",
    "side",
    "disagree",
    "replies",
    "rate_limited",
)


class Handshake:
    """This station's side of the session handshake (see the module doc).

    Not thread-safe: the caller serialises :meth:`beacon` and :meth:`on_hello` (one lock);
    :attr:`view` may be read from any thread (one reference, replaced on adoption).

    Args:
        side_code: this station's side (``teleop.shared.protocol.wire.LOCAL`` / ``REMOTE``).
        epoch: this process's epoch.
        agreement: what this station runs.
        nonce: this process's challenge (random by default).
        auth: the pair's session authenticator, for the per-run key (None: no ``run_auth``).
        not_before_us: HELLOs whose counter (the sender's wall clock, us) is below this are of an
            earlier run: dropped unanswered (0: no such check).
        reply_interval_s: at most one answer per proven peer epoch in this time [s].
        reply_rate_hz, reply_burst: overall answer budget (token bucket).
        memory: peer epochs whose last HELLO counter is remembered.
    """

    def __init__(self, side_code: int, epoch: int, agreement: Agreement, *, nonce: bytes | None = None,
                 auth: Authenticator | None = None, not_before_us: int = 0, reply_interval_s: float = 0.005, reply_rate_hz: float = 200.0, reply_burst: float = 20.0,
                 memory: int = 64) -> None:  # fmt: skip
        self.side_code = side_code
        self.peer_code = 1 - side_code
        self.epoch = epoch
        self.agreement = agreement
        self.nonce = nonce if nonce is not None else new_nonce()
        self.auth = auth
        self.not_before_us = not_before_us
        self.reply_interval_s = reply_interval_s
        self.memory = memory
        self.view = SessionView()
        self.counters: dict[str, int] = dict.fromkeys(HANDSHAKE_COUNTERS, 0)
        self.mismatch: tuple[str, ...] = ()  # fields the latest peer HELLO disagreed on
        self.peer_agreement: Agreement | None = None  # the latest peer HELLO's
        self.peer_adopted_us = False
        self.adopted_at: float | None = None  # when the current peer epoch was adopted [s]
        self._seq = 0
        self._candidates: OrderedDict[int, tuple[int, bytes]] = OrderedDict()  # epoch -> (HELLO seq, nonce)
        self._last_reply: OrderedDict[int, float] = OrderedDict()
        self._bucket = TokenBucket(reply_rate_hz, reply_burst)
        self._latest = 0  # the most recent candidate epoch (our beacons echo it until one is adopted)

    @property
    def peer_epoch(self) -> int:
        """The adopted peer epoch, 0 before the first proof."""
        return self.view.peer_epoch

    def _hello(self, echo_epoch: int, echo_nonce: bytes, wall_s: float) -> HelloMsg:
        self._seq = max(self._seq + 1, int(wall_s * 1e6))  # the wall clock [us], strictly increasing
        adopted = echo_epoch != 0 and echo_epoch == self.view.peer_epoch
        return HelloMsg(
            self.side_code, self.epoch, self._seq, self.nonce, echo_epoch, echo_nonce, adopted, self.agreement
        )

    def beacon(self, wall_s: float = 0.0) -> HelloMsg:
        """The periodic HELLO sent at wall-clock ``wall_s`` [s]: it answers the adopted peer (or the
        latest candidate)."""
        echo = self.view.peer_epoch or self._latest
        known = self._candidates.get(echo)
        return self._hello(echo, known[1], wall_s) if known is not None else self._hello(0, NO_NONCE, wall_s)

    def on_hello(self, msg: HelloMsg, t: float, wall_s: float = 0.0) -> HelloMsg | None:
        """Book an authenticated HELLO received at ``t`` [s] (wall clock ``wall_s`` [s], for the
        answer's counter); returns the answer to send now, if any."""
        c = self.counters
        if msg.side != self.peer_code:
            c["side"] += 1
            return None
        proven = msg.echo_epoch == self.epoch and msg.echo_nonce == self.nonce
        if msg.seq < self.not_before_us and not proven:  # sent before this process existed: a recording
            # (one that echoes this process's nonce cannot be: its sender's wall clock is behind ours,
            # and dropping it would keep a genuine pair with skewed clocks apart for the skew)
            c["old"] += 1
            return None
        if msg.epoch in self.view.stale:
            c["stale"] += 1
            return None
        known = self._candidates.get(msg.epoch)
        if known is not None and msg.seq <= known[0]:
            c["replayed"] += 1
            return None
        c["received"] += 1
        self._remember(msg)
        if not proven:
            # Not proof of anything (a first beacon, or a replay of another run): neither the agreement
            # nor its failure; answered once per epoch, so a first beacon gets its echo.
            c["unproven"] += 1
            return self._answer(msg, t, wall_s) if known is None else None
        self.peer_agreement = msg.agreement
        self.mismatch = tuple(self.agreement.mismatch(msg.agreement))
        if self.mismatch:  # never adopted; our beacons echo it, so the peer sees the mismatch proven too
            c["disagree"] += 1
            return None
        if msg.epoch != self.view.peer_epoch:
            self._adopt(msg, t)
        self.peer_adopted_us = msg.adopted
        return None if msg.adopted else self._answer(msg, t, wall_s)  # adopted: both sides are done

    def _remember(self, msg: HelloMsg) -> None:
        """Keep ``msg``'s epoch as a candidate (its counter and nonce), the adopted one never forgotten."""
        self._candidates[msg.epoch] = (msg.seq, msg.nonce)
        self._candidates.move_to_end(msg.epoch)
        while len(self._candidates) > self.memory:
            oldest = next(iter(self._candidates))
            if oldest == self.view.peer_epoch:
                self._candidates.move_to_end(oldest)
                continue
            del self._candidates[oldest]
        self._latest = msg.epoch

    def _adopt(self, msg: HelloMsg, t: float) -> None:
        """Adopt ``msg``'s epoch (proven, agreeing): the one it replaces goes stale; the run key is derived."""
        old = self.view.peer_epoch
        run_auth = None
        if self.auth is not None:
            ours, theirs = (self.epoch, self.nonce), (msg.epoch, msg.nonce)
            local, remote = (ours, theirs) if self.side_code == LOCAL else (theirs, ours)
            run_auth = self.auth.for_run(local, remote)
        self.view = SessionView(msg.epoch, self.view.stale | {old} if old else self.view.stale, run_auth)
        self.adopted_at = t
        self.counters["adopted"] += 1
        if old:
            self.counters["replaced"] += 1

    def _answer(self, msg: HelloMsg, t: float, wall_s: float) -> HelloMsg | None:
        """The answer echoing ``msg``, within the budgets (per epoch, overall)."""
        last = self._last_reply.get(msg.epoch)
        if (last is not None and t - last < self.reply_interval_s) or not self._bucket.take(t):
            self.counters["rate_limited"] += 1
            return None
        self._last_reply[msg.epoch] = t
        self._last_reply.move_to_end(msg.epoch)
        while len(self._last_reply) > self.memory:
            self._last_reply.popitem(last=False)
        self.counters["replies"] += 1
        return self._hello(msg.epoch, msg.nonce, wall_s)


CLOCK_COUNTERS = ("pings", "matched", "unmatched", "answered", "unpaired", "replayed", "rate_limited", "side")


class ClockExchange:
    """This station's PINGs waiting for their PONG, and its answers to the peer's PINGs.

    Not thread-safe: the caller serialises the calls (one lock).

    Args:
        side_code: this station's side.
        epoch: this process's epoch (every PING carries it; a PONG must echo it).
        outstanding: PINGs remembered for a PONG (the oldest are forgotten first).
        answer_rate_hz, answer_burst: the answer budget (token bucket).
    """

    def __init__(self, side_code: int, epoch: int, *, outstanding: int = 32, answer_rate_hz: float = 100.0,
                 answer_burst: float = 10.0) -> None:  # fmt: skip
        self.side_code = side_code
        self.peer_code = 1 - side_code
        self.epoch = epoch
        self.outstanding = outstanding
        self.counters: dict[str, int] = dict.fromkeys(CLOCK_COUNTERS, 0)
        self._seq = 0
        self._waiting: OrderedDict[int, float] = OrderedDict()  # seq -> t0
        self._answered: OrderedDict[int, int] = OrderedDict()  # peer epoch -> last seq answered
        self._bucket = TokenBucket(answer_rate_hz, answer_burst)

    def ping(self, t0: float) -> ClockMsg:
        """A new PING sent at ``t0`` [s, own clock], remembered until its PONG."""
        self._seq += 1
        self._waiting[self._seq] = t0
        while len(self._waiting) > self.outstanding:
            self._waiting.popitem(last=False)
        self.counters["pings"] += 1
        return ClockMsg(PING, self.side_code, self.epoch, self._seq, t0, 0.0, 0.0)

    def on_pong(self, msg: ClockMsg) -> bool:
        """Whether an authenticated PONG answers a PING of ours still waiting (then it is used once)."""
        if msg.kind != PONG or msg.side != self.peer_code:
            self.counters["side"] += 1
            return False
        t0 = self._waiting.get(msg.seq) if msg.epoch == self.epoch else None
        if t0 is None or t0 != msg.t0:
            self.counters["unmatched"] += 1
            return False
        del self._waiting[msg.seq]
        self.counters["matched"] += 1
        return True

    def answer(self, msg: ClockMsg, peer_epoch: int, t1: float, t2: float) -> ClockMsg | None:
        """The PONG to an authenticated PING received at ``t1`` and answered at ``t2`` [s], or None."""
        c = self.counters
        if msg.kind != PING or msg.side != self.peer_code:
            c["side"] += 1
            return None
        if msg.epoch != peer_epoch or peer_epoch == 0:
            c["unpaired"] += 1
            return None
        last = self._answered.get(msg.epoch, -1)
        if msg.seq <= last:
            c["replayed"] += 1
            return None
        if not self._bucket.take(t1):
            c["rate_limited"] += 1
            return None
        self._answered[msg.epoch] = msg.seq
        self._answered.move_to_end(msg.epoch)
        while len(self._answered) > 16:
            self._answered.popitem(last=False)
        c["answered"] += 1
        return ClockMsg(PONG, self.side_code, msg.epoch, msg.seq, msg.t0, t1, t2)
