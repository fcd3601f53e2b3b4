"""Loss models of the emulated channel: per message, whether it is dropped.

Models with memory (Gilbert-Elliott) keep it as explicit mutable state; the draws come from
a ``random.Random`` the caller owns. :func:`loss_from_config` reads a ``loss`` table.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from teleop.shared.config import Spec, check, field_spec, load
from teleop.shared.protocol.delay import kind_of


class LossModel(Protocol):
    """Decides per message whether it is lost."""

    def drop(self, rng: random.Random) -> bool:
        """True if the next message is lost (called once per pushed message, in push order)."""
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
        return False

    @property
    def expected_loss(self) -> float:
        return 0.0

    def describe(self) -> dict[str, Any]:
        return {"kind": "none"}


@dataclass(frozen=True, slots=True)
class BernoulliLoss:
    """Independent losses with probability ``p`` per message."""

    p: float = probability(help="loss probability per message")

    def __post_init__(self) -> None:
        check(self)

    def drop(self, rng: random.Random) -> bool:
        return rng.random() < self.p

    @property
    def expected_loss(self) -> float:
        return self.p

    def describe(self) -> dict[str, Any]:
        return {"kind": "bernoulli", "p": self.p}


@dataclass(slots=True)
class GilbertElliottLoss:
    """Two-state Markov (bursty) loss: per message the hidden state moves first, then the
    message is lost with the new state's probability. ``bad`` is **mutable state** (starts good).
    With ``loss_good = 0`` and ``loss_bad = 1`` (Gilbert) bursts last ``1 / p_bad_to_good``
    messages on average."""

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


_LOSS_KINDS: dict[str, Any] = {"none": NoLoss, "bernoulli": BernoulliLoss, "gilbert_elliott": GilbertElliottLoss}


def loss_from_config(table: Mapping[str, Any], where: str) -> LossModel:
    """Parse a loss table (``kind`` = none | bernoulli | gilbert_elliott); a ConfigError names the dotted field."""
    return load(_LOSS_KINDS[kind_of(table, where, _LOSS_KINDS)], table, where, extra=("kind",))
