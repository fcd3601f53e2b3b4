"""Emulated network channel: delay profiles, loss models and a sans-I/O delay line.

The channel sits between the two stations (in the offline simulator) or on a daemon's
egress path (in the real deployment). It contains no clock reads, no threads and no I/O:
the caller passes the time in, ``push(t, message)`` when a message is sent and
``pop_ready(t)`` on every tick to collect what has "arrived".

* A **delay profile** maps the send time ``t`` (s) to a one-way delay (s), optionally
  drawing from a ``random.Random`` (jitter). Profiles are frozen dataclasses and never
  return a negative delay: any negative value is clamped to 0.0.
* A **loss model** decides, per message, whether it is dropped. Models with memory
  (Gilbert-Elliott) keep that memory as explicit mutable state.
* A :class:`DelayLine` combines the two with a heap of pending messages, optional
  duplication and an optional FIFO (no-reordering) constraint.

Randomness is deterministic given the integer ``seed`` passed to :class:`DelayLine`.
Loss, delay and duplication draws use three independent ``random.Random`` streams derived
from that seed, so (for example) changing the delay profile does not change which messages
are lost.

All times are in seconds (s), angular frequencies in rad/s, phases in rad.
"""

from __future__ import annotations

import bisect
import heapq
import math
import os
import random
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple, Protocol

from teleop.shared.config import ConfigError, Spec, check, check_keys, convert, field_spec, get_table, join, load

__all__ = [
    "DelayProfile",
    "ConstantDelay",
    "SinusoidDelay",
    "JitterDelay",
    "TraceDelay",
    "paper_T_l",
    "paper_T_r",
    "LossModel",
    "NoLoss",
    "BernoulliLoss",
    "GilbertElliottLoss",
    "Released",
    "ChannelStats",
    "DelayLine",
    "channel_from_config",
    "delay_from_config",
    "loss_from_config",
]

_sin = math.sin


# --------------------------------------------------------------------------------------
# Delay profiles
# --------------------------------------------------------------------------------------


class DelayProfile(Protocol):
    """A one-way delay as a function of send time.

    ``delay(t, rng)`` returns the delay (s, >= 0, finite) applied to a message sent at
    time ``t`` (s). Deterministic profiles ignore ``rng``; random ones draw from it.
    """

    def delay(self, t: float, rng: random.Random) -> float:
        """Delay (s, >= 0) for a message sent at ``t`` (s)."""
        ...

    def describe(self) -> dict[str, Any]:
        """Short JSON-serialisable description (for ``meta.json``)."""
        ...


@dataclass(frozen=True, slots=True)
class ConstantDelay:
    """A fixed one-way delay.

    Attributes:
        seconds: the delay (s), >= 0.
    """

    seconds: float = field_spec(unit="s", ge=0.0, help="the delay")

    def __post_init__(self) -> None:
        check(self)

    def delay(self, t: float, rng: random.Random) -> float:
        """The constant delay (s); ``t`` and ``rng`` are ignored."""
        return self.seconds

    def describe(self) -> dict[str, Any]:
        """``{"kind": "constant", "seconds": ...}``."""
        return {"kind": "constant", "seconds": self.seconds}


@dataclass(frozen=True, slots=True)
class SinusoidDelay:
    """A delay ``offset + sum_k a_k * sin(w_k * t + p_k)``, clamped at 0.

    Attributes:
        offset: constant part (s).
        terms: tuple of ``(amplitude_s, omega_rad_s, phase_rad)`` triples.

    If the sum dips below zero the returned delay is 0.0 (a message cannot arrive before
    it was sent); choose ``offset >= sum |a_k|`` to avoid clamping.
    """

    offset: float = field_spec(unit="s", ge=0.0, help="constant part")
    terms: tuple[tuple[float, float, float], ...] = field_spec((), help="[amplitude_s, omega_rad_s, phase_rad] each")

    def __post_init__(self) -> None:
        check(self)
        object.__setattr__(self, "terms", _terms(self.terms, "terms"))

    @classmethod
    def paper_T_l(cls) -> SinusoidDelay:  # noqa: N802 (the paper's symbol)
        """The paper's local-to-remote delay: ``0.5 + 0.02 sin 3t + 0.03 sin 4t`` (s)."""
        return cls(0.5, ((0.02, 3.0, 0.0), (0.03, 4.0, 0.0)))

    @classmethod
    def paper_T_r(cls) -> SinusoidDelay:  # noqa: N802 (the paper's symbol)
        """The paper's remote-to-local delay: ``0.51 + 0.1 sin 2t`` (s)."""
        return cls(0.51, ((0.1, 2.0, 0.0),))

    def delay(self, t: float, rng: random.Random) -> float:
        """``max(0, offset + sum a sin(w t + p))`` (s) at send time ``t`` (s)."""
        d = self.offset
        for a, w, p in self.terms:
            d += a * _sin(w * t + p)
        return d if d > 0.0 else 0.0

    def describe(self) -> dict[str, Any]:
        """``{"kind": "sinusoid", "offset": ..., "terms": [[a, w, p], ...]}``."""
        return {
            "kind": "sinusoid",
            "offset": self.offset,
            "terms": [list(term) for term in self.terms],
        }


def paper_T_l() -> SinusoidDelay:  # noqa: N802 (the paper's symbol)
    """The paper's local-to-remote delay ``T_l(t) = 0.5 + 0.02 sin 3t + 0.03 sin 4t`` (s)."""
    return SinusoidDelay.paper_T_l()


def paper_T_r() -> SinusoidDelay:  # noqa: N802 (the paper's symbol)
    """The paper's remote-to-local delay ``T_r(t) = 0.51 + 0.1 sin 2t`` (s)."""
    return SinusoidDelay.paper_T_r()


def _terms(value: Any, path: str) -> tuple[tuple[float, float, float], ...]:
    """``[[amplitude_s, omega_rad_s, phase_rad], ...]`` checked (each a finite number)."""
    if not isinstance(value, list | tuple):
        raise ConfigError(path, f"expected a list of [amplitude, omega, phase], got {value!r}")
    terms: list[tuple[float, float, float]] = []
    for i, term in enumerate(value):
        tpath = join(path, i)
        if not isinstance(term, list | tuple) or len(term) != 3:
            raise ConfigError(tpath, f"expected [amplitude_s, omega_rad_s, phase_rad], got {term!r}")
        a, w, p = (
            convert(_ANY, float, v, join(tpath, n)) for v, n in zip(term, ("amplitude", "omega", "phase"), strict=True)
        )
        terms.append((a, w, p))
    return tuple(terms)


_ANY = Spec()
JitterDistribution = Literal["uniform", "normal"]


@dataclass(frozen=True, slots=True)
class JitterDelay:
    """A base profile plus random jitter, clamped at 0.

    Attributes:
        base: the underlying profile.
        distribution: ``"uniform"``: add ``U(-spread, spread)``; ``"normal"``: add
            ``N(0, spread**2)`` (``spread`` is the standard deviation).
        spread: half-width (uniform) or standard deviation (normal) of the jitter (s), >= 0.

    Clamping at 0 biases the mean upwards when the base delay is within a few ``spread``
    of zero.
    """

    base: DelayProfile = field(metadata={"config": False})
    distribution: JitterDistribution = field_spec(help="uniform: U(-spread, spread); normal: N(0, spread^2)")
    spread: float = field_spec(unit="s", ge=0.0, help="half-width (uniform) or standard deviation (normal)")

    def __post_init__(self) -> None:
        check(self)

    def delay(self, t: float, rng: random.Random) -> float:
        """Base delay at ``t`` plus one jitter draw from ``rng`` (s, >= 0)."""
        d = self.base.delay(t, rng)
        if self.distribution == "uniform":
            d += self.spread * (2.0 * rng.random() - 1.0)
        else:
            d += rng.gauss(0.0, self.spread)
        return d if d > 0.0 else 0.0

    def describe(self) -> dict[str, Any]:
        """``{"kind": "jitter", "base": {...}, "distribution": ..., "spread": ...}``."""
        return {
            "kind": "jitter",
            "base": self.base.describe(),
            "distribution": self.distribution,
            "spread": self.spread,
        }


_SPLIT = re.compile(r"[,;\s]+")


@dataclass(frozen=True, slots=True)
class TraceDelay:
    """A recorded delay trace, linearly interpolated in send time.

    Attributes:
        times: send times (s), non-decreasing; a repeated time makes a step (the value
            after the step applies from that time on).
        delays: delays (s) at those times, finite and >= 0; same length as ``times``.
        source: where the trace came from (file path or ``""``), for :meth:`describe`.

    Before the first time the first delay is held; after the last, the last delay.
    """

    times: tuple[float, ...]
    delays: tuple[float, ...]
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        times = tuple(float(v) for v in self.times)
        delays = tuple(float(v) for v in self.delays)
        if len(times) != len(delays):
            raise ConfigError("delays", f"expected {len(times)} values (one per time), got {len(delays)}")
        if not times:
            raise ConfigError("times", "a trace needs at least one point")
        for i, (t, d) in enumerate(zip(times, delays, strict=True)):
            _check_trace_point(t, d, times[i - 1] if i else None, f"[{i}]")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "delays", delays)

    @classmethod
    def _checked(cls, times: list[float], delays: list[float], source: str, rows: list[str]) -> TraceDelay:
        """The trace, each point checked once (by the constructor); an error names ``rows[i]``."""
        try:
            return cls(tuple(times), tuple(delays), source=source)
        except ConfigError as exc:
            raise ConfigError(rows[int(exc.field[1:-1])], exc.reason) from None

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> TraceDelay:
        """Load a trace from a text or ``.npz`` file.

        Text (CSV or whitespace-separated): two columns ``t_s, delay_s`` per line; ``#``
        starts a comment; blank lines are skipped; one header line of non-numeric names
        (e.g. ``t_s,delay_s``) is allowed before the first data row. ``.npz``: arrays
        ``t`` and ``delay`` (1-D, same length).

        Raises:
            ConfigError: with ``field`` ``"<path>:<line>"`` (text) or
                ``"<path>:delay[i]"`` (npz) naming the offending entry.
        """
        p = Path(path)
        if p.suffix.lower() == ".npz":
            return cls._from_npz(p)
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(str(p), f"cannot read trace file: {exc}") from exc
        times: list[float] = []
        delays: list[float] = []
        rows: list[str] = []  # where each point came from ("<path>:<line>")
        header_allowed = True
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            where = f"{p}:{lineno}"
            cols = [c for c in _SPLIT.split(line) if c]
            if len(cols) != 2:
                raise ConfigError(where, f"expected 2 columns (t_s, delay_s), got {len(cols)}")
            try:
                t, d = float(cols[0]), float(cols[1])
            except ValueError:
                if header_allowed and all(_is_name(c) for c in cols):
                    header_allowed = False
                    continue
                raise ConfigError(where, f"not a number in {line!r}") from None
            header_allowed = False
            times.append(t)
            delays.append(d)
            rows.append(where)
        if not times:
            raise ConfigError(str(p), "trace file has no data rows")
        return cls._checked(times, delays, str(p), rows)

    @classmethod
    def _from_npz(cls, p: Path) -> TraceDelay:
        import numpy as np  # batch I/O only; not used in the hot path

        try:
            with np.load(p, allow_pickle=False) as data:
                missing = [k for k in ("t", "delay") if k not in data.files]
                if missing:
                    raise ConfigError(str(p), f"missing array(s) {', '.join(missing)} (have {data.files})")
                t_arr = np.asarray(data["t"], dtype=float)
                d_arr = np.asarray(data["delay"], dtype=float)
        except ConfigError:
            raise
        except (OSError, ValueError) as exc:
            raise ConfigError(str(p), f"cannot read trace file: {exc}") from exc
        if t_arr.ndim != 1 or d_arr.ndim != 1 or t_arr.shape != d_arr.shape:
            raise ConfigError(str(p), f"t and delay must be 1-D of equal length, got {t_arr.shape}, {d_arr.shape}")
        if t_arr.size == 0:
            raise ConfigError(str(p), "trace file has no data rows")
        rows = [f"{p}:[{i}]" for i in range(t_arr.size)]
        return cls._checked([float(v) for v in t_arr], [float(v) for v in d_arr], str(p), rows)

    def delay(self, t: float, rng: random.Random) -> float:
        """Linearly interpolated delay (s) at send time ``t`` (s); held outside the range."""
        times = self.times
        i = bisect.bisect_right(times, t)
        if i == 0:
            return self.delays[0]
        if i == len(times):
            return self.delays[-1]
        t0 = times[i - 1]
        d0 = self.delays[i - 1]
        return d0 + (self.delays[i] - d0) * (t - t0) / (times[i] - t0)

    def describe(self) -> dict[str, Any]:
        """Kind, source, number of points, time span and delay range."""
        return {
            "kind": "trace",
            "source": self.source,
            "points": len(self.times),
            "t_range": [self.times[0], self.times[-1]],
            "delay_range": [min(self.delays), max(self.delays)],
        }


def _is_name(token: str) -> bool:
    return bool(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_\-\[\]()./]*", token))


def _check_trace_point(t: float, d: float, prev_t: float | None, where: str) -> None:
    if not math.isfinite(t):
        raise ConfigError(where, f"time must be finite, got {t}")
    if not math.isfinite(d):
        raise ConfigError(where, f"delay must be finite, got {d}")
    if d < 0.0:
        raise ConfigError(where, f"delay must be >= 0, got {d}")
    if prev_t is not None and t < prev_t:
        raise ConfigError(where, f"times must be non-decreasing, got {t} after {prev_t}")


# --------------------------------------------------------------------------------------
# Loss models
# --------------------------------------------------------------------------------------


class LossModel(Protocol):
    """Decides per message whether it is lost.

    ``drop(rng)`` is called once per pushed message, in push order, and may update the
    model's state. ``expected_loss`` is the long-run loss fraction in [0, 1].
    """

    def drop(self, rng: random.Random) -> bool:
        """True if the next message is lost."""
        ...

    @property
    def expected_loss(self) -> float:
        """Long-run expected fraction of messages lost."""
        ...

    def describe(self) -> dict[str, Any]:
        """Short JSON-serialisable description (for ``meta.json``)."""
        ...


PROBABILITY = Spec(ge=0.0, le=1.0, help="a probability")


def probability(**kw: Any) -> Any:
    """A probability field (in [0, 1])."""
    return field_spec(ge=0.0, le=1.0, **kw)


@dataclass(frozen=True, slots=True)
class NoLoss:
    """Never drops a message (and draws nothing from ``rng``)."""

    def drop(self, rng: random.Random) -> bool:
        """Always False."""
        return False

    @property
    def expected_loss(self) -> float:
        """0.0."""
        return 0.0

    def describe(self) -> dict[str, Any]:
        """``{"kind": "none"}``."""
        return {"kind": "none"}


@dataclass(frozen=True, slots=True)
class BernoulliLoss:
    """Independent losses with probability ``p`` per message.

    Attributes:
        p: loss probability in [0, 1].
    """

    p: float = probability(help="loss probability per message")

    def __post_init__(self) -> None:
        check(self)

    def drop(self, rng: random.Random) -> bool:
        """One draw: lost with probability ``p``."""
        return rng.random() < self.p

    @property
    def expected_loss(self) -> float:
        """``p``."""
        return self.p

    def describe(self) -> dict[str, Any]:
        """``{"kind": "bernoulli", "p": ...}``."""
        return {"kind": "bernoulli", "p": self.p}


@dataclass(slots=True)
class GilbertElliottLoss:
    """Two-state Markov (bursty) loss.

    Per message the hidden state first moves (good -> bad with probability
    ``p_good_to_bad``, bad -> good with ``p_bad_to_good``), then the message is lost with
    probability ``loss_good`` or ``loss_bad`` according to the new state.

    Attributes:
        p_good_to_bad: transition probability good -> bad per message, in [0, 1].
        p_bad_to_good: transition probability bad -> good per message, in [0, 1].
        loss_good: loss probability in the good state, in [0, 1].
        loss_bad: loss probability in the bad state, in [0, 1].
        bad: **mutable state**: True while the chain is in the bad state (starts good).

    With ``loss_good = 0`` and ``loss_bad = 1`` (the Gilbert model) loss bursts have a
    geometric length of mean ``1 / p_bad_to_good`` messages.
    """

    p_good_to_bad: float = probability(help="transition probability good -> bad per message")
    p_bad_to_good: float = probability(help="transition probability bad -> good per message")
    loss_good: float = probability(default=0.0, help="loss probability in the good state")
    loss_bad: float = probability(default=1.0, help="loss probability in the bad state")
    bad: bool = field(default=False, metadata={"config": False})

    def __post_init__(self) -> None:
        check(self)

    def drop(self, rng: random.Random) -> bool:
        """Advance the state by one message, then draw its loss."""
        if self.bad:
            if rng.random() < self.p_bad_to_good:
                self.bad = False
        elif rng.random() < self.p_good_to_bad:
            self.bad = True
        return rng.random() < (self.loss_bad if self.bad else self.loss_good)

    @property
    def stationary_bad(self) -> float:
        """Long-run fraction of messages seen in the bad state.

        ``p_good_to_bad / (p_good_to_bad + p_bad_to_good)``; when both are 0 the chain
        never leaves its current state, so this is 1.0 if currently bad, else 0.0.
        """
        total = self.p_good_to_bad + self.p_bad_to_good
        if total == 0.0:
            return 1.0 if self.bad else 0.0
        return self.p_good_to_bad / total

    @property
    def expected_loss(self) -> float:
        """Stationary loss rate: ``pi_good * loss_good + pi_bad * loss_bad``."""
        pi_bad = self.stationary_bad
        return (1.0 - pi_bad) * self.loss_good + pi_bad * self.loss_bad

    def describe(self) -> dict[str, Any]:
        """Parameters and the analytic expected loss."""
        return {
            "kind": "gilbert_elliott",
            "p_good_to_bad": self.p_good_to_bad,
            "p_bad_to_good": self.p_bad_to_good,
            "loss_good": self.loss_good,
            "loss_bad": self.loss_bad,
            "expected_loss": self.expected_loss,
        }


# --------------------------------------------------------------------------------------
# Delay line
# --------------------------------------------------------------------------------------


class Released(NamedTuple):
    """A message leaving the delay line.

    Attributes:
        release_time: when it arrives (s) = ``sent_time + applied_delay``.
        sent_time: when it was pushed (s).
        applied_delay: the delay actually applied (s); with ``fifo=True`` it may exceed
            the profile's draw (held back behind an earlier message).
        message: the object pushed (typically ``bytes``).
    """

    release_time: float
    sent_time: float
    applied_delay: float
    message: Any


@dataclass(slots=True)
class ChannelStats:
    """Running counters of a :class:`DelayLine` (mutable, updated by push/pop).

    Attributes:
        pushed: messages offered to ``push`` (each call counts once).
        dropped: of those, lost by the loss model.
        duplicated: extra copies scheduled.
        released: copies returned by ``pop_ready`` (duplicates included).
        reordered: released copies whose send time is earlier than that of a copy
            released before them.
        pending: copies scheduled but not yet released.
        delay_sum: sum of applied delays of released copies (s).
        delay_max: largest applied delay of a released copy (s); 0.0 before any.
    """

    pushed: int = 0
    dropped: int = 0
    duplicated: int = 0
    released: int = 0
    reordered: int = 0
    pending: int = 0
    delay_sum: float = 0.0
    delay_max: float = 0.0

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
        return {
            "pushed": self.pushed,
            "dropped": self.dropped,
            "duplicated": self.duplicated,
            "released": self.released,
            "reordered": self.reordered,
            "pending": self.pending,
            "delay_sum": self.delay_sum,
            "delay_max": self.delay_max,
            "delay_mean": self.delay_mean,
            "loss_rate": self.loss_rate,
        }


class DelayLine:
    """A one-way emulated link: loss, time-varying delay, duplication, optional FIFO.

    Sans-I/O: ``push(t, msg)`` when a message is sent at time ``t`` (s);
    ``pop_ready(t)`` returns everything whose release time is ``<= t``. Times must be
    finite; they need not be monotonic across calls, but release times only make sense
    relative to the ``t`` passed to ``pop_ready``. Both operations are O(log n) in the
    number of pending messages.

    Args:
        profile: the delay profile (s).
        loss: the loss model; stateful models are advanced by this line, so do not share
            one instance between lines.
        seed: seeds three independent ``random.Random`` streams (loss, delay, duplicate).
        duplicate: probability in [0, 1] that a delivered message is also delivered a
            second time, with its own independently drawn delay (a dropped message is
            never duplicated).
        fifo: if True, release times are made non-decreasing in push order (a message is
            held back behind an earlier one), so messages never reorder.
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
        self.fifo = convert(_ANY, bool, fifo, "fifo")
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

    def next_release_time(self) -> float | None:
        """Release time (s) of the earliest pending copy, or None if nothing is pending."""
        return self._heap[0][0] if self._heap else None

    def describe(self) -> dict[str, Any]:
        """Profile, loss model, duplicate probability, FIFO flag and seed (for meta.json)."""
        return {
            "delay": self.profile.describe(),
            "loss": self.loss.describe(),
            "duplicate": self.duplicate,
            "fifo": self.fifo,
            "seed": self.seed,
        }


# --------------------------------------------------------------------------------------
# Config parsing
# --------------------------------------------------------------------------------------

_DELAY_KINDS: dict[str, Any] = {
    "constant": ConstantDelay,
    "sinusoid": SinusoidDelay,
    "paper_T_l": SinusoidDelay.paper_T_l,
    "paper_T_r": SinusoidDelay.paper_T_r,
    "trace": TraceDelay,
}
_LOSS_KINDS: dict[str, Any] = {"none": NoLoss, "bernoulli": BernoulliLoss, "gilbert_elliott": GilbertElliottLoss}


def _kind(table: Mapping[str, Any], where: str, kinds: Mapping[str, Any]) -> str:
    if "kind" not in table:
        raise ConfigError(join(where, "kind"), "missing field")
    return convert(Spec(choices=tuple(kinds)), str, table["kind"], join(where, "kind"))


def delay_from_config(
    table: Mapping[str, Any], where: str, *, base_dir: str | os.PathLike[str] | None = None
) -> DelayProfile:
    """Parse a delay table (``kind`` = constant | sinusoid | paper_T_l | paper_T_r | trace).

    Fields: ``constant``: ``seconds`` (s, >= 0). ``sinusoid``: ``offset`` (s, >= 0),
    ``terms`` = list of ``[amplitude_s, omega_rad_s, phase_rad]``. ``trace``: ``path``
    (relative paths resolved against ``base_dir``, else the working directory).

    Raises:
        ConfigError: naming the dotted field (``where.kind``, ``where.terms[1]``, ...).
    """
    kind = _kind(table, where, _DELAY_KINDS)
    if kind in ("paper_T_l", "paper_T_r"):
        check_keys(table, {"kind"}, where)
        return _DELAY_KINDS[kind]()
    if kind != "trace":
        return load(_DELAY_KINDS[kind], table, where, extra=("kind",))
    check_keys(table, {"kind", "path"}, where)
    path_field = join(where, "path")
    raw = convert(_ANY, str, table["path"], path_field) if "path" in table else ""
    if not raw:
        raise ConfigError(path_field, "must not be empty")
    path = Path(raw)
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    try:
        return TraceDelay.from_file(path)
    except ConfigError as exc:
        raise ConfigError(path_field, str(exc)) from exc


def loss_from_config(table: Mapping[str, Any], where: str) -> LossModel:
    """Parse a loss table (``kind`` = none | bernoulli | gilbert_elliott).

    Fields: ``bernoulli``: ``p``. ``gilbert_elliott``: ``p_good_to_bad``,
    ``p_bad_to_good``, ``loss_good`` (default 0), ``loss_bad`` (default 1). All in [0, 1].

    Raises:
        ConfigError: naming the dotted field.
    """
    return load(_LOSS_KINDS[_kind(table, where, _LOSS_KINDS)], table, where, extra=("kind",))


def channel_from_config(
    table: Mapping[str, Any],
    where: str,
    *,
    seed: int,
    base_dir: str | os.PathLike[str] | None = None,
) -> DelayLine:
    """Build a :class:`DelayLine` from one channel table.

    ``table`` is the contents of e.g. ``[channel.local_to_remote]`` and ``where`` its
    dotted path (used in error messages). Fields:

    * ``delay`` (table, required): see :func:`delay_from_config`.
    * ``jitter`` (table, optional): ``distribution`` = uniform | normal, ``spread`` (s, >= 0).
    * ``loss`` (table, optional, default none): see :func:`loss_from_config`.
    * ``duplicate`` (probability, default 0.0); ``fifo`` (bool, default false).

    Each value is checked once, by the class that holds it.

    Raises:
        ConfigError: naming the dotted field (e.g. ``channel.local_to_remote.loss.p``).
    """
    check_keys(table, {"delay", "jitter", "loss", "duplicate", "fifo"}, where)
    profile = delay_from_config(
        get_table(table, "delay", where, required=True), join(where, "delay"), base_dir=base_dir
    )
    if "jitter" in table:
        jwhere = join(where, "jitter")
        profile = load(JitterDelay, get_table(table, "jitter", where), jwhere, given={"base": profile})
    loss: LossModel = NoLoss()
    if "loss" in table:
        loss = loss_from_config(get_table(table, "loss", where), join(where, "loss"))
    try:
        return DelayLine(profile, loss, seed=seed, duplicate=table.get("duplicate", 0.0), fifo=table.get("fifo", False))
    except ConfigError as exc:
        raise ConfigError(join(where, exc.field), exc.reason) from None
