"""Time signals used by scenarios: sums of sinusoids, pulses, piecewise-constant scripts.

All are frozen dataclasses evaluated as ``signal(t)`` with t in seconds; pure and cheap.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from teleop.shared.config import ConfigError, check_keys, get_float, get_vector, join
from teleop.shared.model.chain import JointVec


@dataclass(frozen=True, slots=True)
class Sinusoids:
    """offset + sum_k a_k sin(omega_k t + phase_k), the same on every joint (N m or s).

    Attributes:
        offset: constant term.
        terms: (amplitude, omega in rad/s, phase in rad) triples.
    """

    offset: float = 0.0
    terms: tuple[tuple[float, float, float], ...] = ()

    def __call__(self, t: float) -> float:
        value = self.offset
        for amplitude, omega, phase in self.terms:
            value += amplitude * math.sin(omega * t + phase)
        return value

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str) -> Sinusoids:
        """Parse ``{offset = 0.3, terms = [[0.2, 2.0, 0.0], ...]}``."""
        check_keys(table, {"offset", "terms"}, where)
        offset = get_float(table, "offset", where, default=0.0)
        raw = table.get("terms", [])
        if not isinstance(raw, list):
            raise ConfigError(join(where, "terms"), "expected a list of [amplitude, omega, phase]")
        terms = []
        for i, term in enumerate(raw):
            path = join(join(where, "terms"), i)
            if not isinstance(term, list) or len(term) not in (2, 3):
                raise ConfigError(path, "expected [amplitude, omega_rad_s] or [amplitude, omega, phase]")
            values = get_vector({"v": term}, "v", path, length=len(term))
            terms.append((values[0], values[1], values[2] if len(values) == 3 else 0.0))
        return cls(offset, tuple(terms))


@dataclass(frozen=True, slots=True)
class Pulse:
    """A constant joint torque ``torque`` (N m, one per joint) applied for start <= t < stop (s)."""

    start: float
    stop: float
    torque: JointVec

    def __call__(self, t: float) -> JointVec:
        return self.torque if self.start <= t < self.stop else (0.0,) * len(self.torque)


@dataclass(frozen=True, slots=True)
class SetpointScript:
    """Piecewise-constant joint set-points: ``points[k] = (t_k, q_k)`` holds from t_k on.

    Before the first point there is no set-point (``None``). With ``repeat_period`` > 0 the
    script repeats: t is folded into [first_t, first_t + repeat_period).
    """

    points: tuple[tuple[float, JointVec], ...]
    repeat_period: float = 0.0

    def __call__(self, t: float) -> JointVec | None:
        points = self.points
        if not points or t < points[0][0]:
            return None
        if self.repeat_period > 0.0:
            t = points[0][0] + (t - points[0][0]) % self.repeat_period
        current = points[0][1]
        for start, q in points:
            if t >= start:
                current = q
            else:
                break
        return current
