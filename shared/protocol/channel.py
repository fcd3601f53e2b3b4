"""Emulated network channel: :class:`DelayLine`, a sans-I/O delay line over a delay profile
(:mod:`teleop.shared.protocol.delay`) and a loss model (:mod:`teleop.shared.protocol.loss`).

It sits between the two stations in the offline simulator, and on a daemon's egress path. No
clock reads, threads or I/O: ``push(t, message)`` when a message is sent, ``pop_ready(t)`` on
every tick. Loss, delay and duplication draw from three ``random.Random`` streams derived from
the integer ``seed`` (changing the delay profile does not change which messages are lost).
Times in s.
"""

from __future__ import annotations

import heapq
import math
import os
import random
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

from teleop.shared.config import ConfigError, Spec, check_keys, convert, get_table, join, load
from teleop.shared.protocol.delay import DelayProfile, JitterDelay, delay_from_config
from teleop.shared.protocol.loss import PROBABILITY, LossModel, NoLoss, loss_from_config


class Released(NamedTuple):
    """A message leaving the delay line (times in s)."""

    release_time: float  # when it arrives: sent_time + applied_delay
    sent_time: float  # when it was pushed
    applied_delay: float  # with fifo=True it may exceed the profile's draw (held back behind an earlier message)
    message: Any  # the object pushed (typically bytes)


@dataclass(slots=True)
class ChannelStats:
    """Running counters of a :class:`DelayLine` (mutable, updated by push/pop)."""

    pushed: int = 0  # messages offered to push (each call counts once)
    dropped: int = 0  # of those, lost by the loss model
    duplicated: int = 0  # extra copies scheduled
    released: int = 0  # copies returned by pop_ready (duplicates included)
    reordered: int = 0  # released copies sent before a copy released earlier
    pending: int = 0  # copies scheduled, not yet released
    delay_sum: float = 0.0  # applied delays of released copies [s]
    delay_max: float = 0.0  # the largest of them [s]

    @property
    def delay_mean(self) -> float:
        """Mean applied delay of released copies (s); 0.0 before any."""
        return self.delay_sum / self.released if self.released else 0.0

    @property
    def loss_rate(self) -> float:
        """Measured fraction of pushed messages dropped; 0.0 before any."""
        return self.dropped / self.pushed if self.pushed else 0.0

    def as_dict(self) -> dict[str, Any]:
        """All counters plus ``delay_mean`` and ``loss_rate``, JSON-serialisable."""
        return asdict(self) | {"delay_mean": self.delay_mean, "loss_rate": self.loss_rate}


class DelayLine:
    """A one-way emulated link: loss, time-varying delay, duplication, optional FIFO.

    ``push(t, msg)`` and ``pop_ready(t)`` are O(log n) in the pending messages; times [s] must be
    finite, not necessarily monotonic.

    Args:
        profile: the delay profile.
        loss: the loss model (a stateful one is advanced by this line: do not share it).
        seed: seeds the three ``random.Random`` streams (loss, delay, duplicate).
        duplicate: probability that a delivered message is delivered again, with its own delay.
        fifo: release times non-decreasing in push order (held back behind an earlier message).
    """

    __slots__ = (
        "profile",
        "loss",
        "seed",
        "duplicate",
        "fifo",
        "stats",
        "_heap",
        "_count",
        "_last_release",
        "_max_sent_released",
        "_loss_rng",
        "_delay_rng",
        "_dup_rng",
    )

    def __init__(
        self,
        profile: DelayProfile,
        loss: LossModel | None = None,
        *,
        seed: int,
        duplicate: float = 0.0,
        fifo: bool = False,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        self.profile = profile
        self.loss: LossModel = NoLoss() if loss is None else loss
        self.seed = seed
        self.duplicate = convert(PROBABILITY, float, duplicate, "duplicate")
        self.fifo = convert(Spec(), bool, fifo, "fifo")
        self.stats = ChannelStats()
        self._heap: list[tuple[float, int, float, float, Any]] = []
        self._count = 0
        self._last_release = -math.inf
        self._max_sent_released = -math.inf
        self._loss_rng = random.Random(f"teleop.channel:{seed}:loss")
        self._delay_rng = random.Random(f"teleop.channel:{seed}:delay")
        self._dup_rng = random.Random(f"teleop.channel:{seed}:duplicate")

    def __len__(self) -> int:
        """Number of pending copies."""
        return len(self._heap)

    def push(self, t: float, message: Any) -> bool:
        """Send ``message`` at time ``t`` (s).

        Returns:
            False if the loss model dropped it, True if it was scheduled (possibly twice).
        """
        if not -math.inf < t < math.inf:
            raise ValueError(f"send time must be finite, got {t}")
        stats = self.stats
        stats.pushed += 1
        if self.loss.drop(self._loss_rng):
            stats.dropped += 1
            return False
        self._schedule(t, message)
        if self.duplicate > 0.0 and self._dup_rng.random() < self.duplicate:
            stats.duplicated += 1
            self._schedule(t, message)
        return True

    def _schedule(self, t: float, message: Any) -> None:
        d = self.profile.delay(t, self._delay_rng)
        release = t + d
        if self.fifo:
            if release < self._last_release:
                release = self._last_release
                d = release - t
            else:
                self._last_release = release
        self._count += 1
        heapq.heappush(self._heap, (release, self._count, t, d, message))
        self.stats.pending += 1

    def pop_ready(self, t: float) -> list[Released]:
        """All copies with release time ``<= t`` (s), in release order (ties: push order)."""
        heap = self._heap
        if not heap or heap[0][0] > t:
            return []
        out: list[Released] = []
        stats = self.stats
        max_sent = self._max_sent_released
        pop = heapq.heappop
        while heap and heap[0][0] <= t:
            release, _, sent, d, message = pop(heap)
            if sent < max_sent:
                stats.reordered += 1
            else:
                max_sent = sent
            stats.delay_sum += d
            if d > stats.delay_max:
                stats.delay_max = d
            out.append(Released(release, sent, d, message))
        self._max_sent_released = max_sent
        stats.released += len(out)
        stats.pending = len(heap)
        return out

    def describe(self) -> dict[str, Any]:
        """Profile, loss model, duplicate probability, FIFO flag and seed (for meta.json)."""
        return {
            "delay": self.profile.describe(),
            "loss": self.loss.describe(),
            "duplicate": self.duplicate,
            "fifo": self.fifo,
            "seed": self.seed,
        }


def channel_from_config(
    table: Mapping[str, Any],
    where: str,
    *,
    seed: int,
    base_dir: str | os.PathLike[str] | None = None,
) -> DelayLine:
    """A :class:`DelayLine` from one channel table (e.g. ``[channel.local_to_remote]`` at dotted
    path ``where``): ``delay`` (required), ``jitter``, ``loss`` (default none) sub-tables,
    ``duplicate`` (default 0) and ``fifo`` (default false). A ConfigError names the dotted field."""
    check_keys(table, {"delay", "jitter", "loss", "duplicate", "fifo"}, where)
    profile = delay_from_config(
        get_table(table, "delay", where, required=True), join(where, "delay"), base_dir=base_dir
    )
    if "jitter" in table:
        profile = load(JitterDelay, get_table(table, "jitter", where), join(where, "jitter"), given={"base": profile})
    loss: LossModel = NoLoss()
    if "loss" in table:
        loss = loss_from_config(get_table(table, "loss", where), join(where, "loss"))
    try:
        return DelayLine(profile, loss, seed=seed, duplicate=table.get("duplicate", 0.0), fifo=table.get("fifo", False))
    except ConfigError as exc:
        raise ConfigError(join(where, exc.field), exc.reason) from None
