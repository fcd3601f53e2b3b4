"""The safety layer under every law: limits, reflexes that latch, a hold that is safe.

Pure and I/O-free; :class:`teleop.shared.core.coupling.PeerCoupling` and :class:`teleop.shared.core.station.Station`
use it. The model is a robot arm's reflexes (Franka-style, ros2_control joint limits,
IEC 60204-1 stop category 2): a limit that is broken drops the station to its safe hold, and
it **stays** there until an explicit re-arm, or, where the scenario allows automatic recovery,
until a back-off that grows with each trip (a bounded number of times). What trips:

* ``position``: a joint beyond its hard limit ``[q_min, q_max]`` (rad);
* ``velocity``: this arm's or the peer's joint speed beyond ``velocity_limit`` (rad/s);
* ``coordination``: ``max_i |q_peer,i - q_i|`` beyond ``coordination_error`` while coupled (rad);
* ``fault``: a non-finite value anywhere in a step.

What is limited without tripping, on every torque the station applies (law, blend or hold):

* ``torque_limit`` (N m, per joint, from the scenario's side): saturation;
* ``torque_rate`` (N m/s): the change from one step to the next, so no hold, re-arm or
  impact makes the torque jump;
* soft position limits, ``soft_margin`` inside the hard ones: a spring-damper pushes back on a
  joint that enters the margin, so the hard limit is reached only when something pushes hard.

The hold is nominal gravity compensation plus damping (:func:`teleop.shared.model.laws.hold_torque`),
through the same torque and rate limits. Every trip is recorded with its cause and values.
``docs/SAFETY.md`` says how to re-arm.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from teleop.shared.config import ConfigError, check_keys, get_float, get_int, get_str, get_vector, join
from teleop.shared.model.arm import ArmParams, Vec2, gravity_torque

REFLEXES = ("position", "velocity", "coordination", "fault")
RECOVERY = ("latch", "auto")
MAX_JOINT_SPEED = 30.0
"""rad/s: beyond what the arms of this project can do (the fastest joint of the paper
scenarios moves at 2.2 rad/s); a ``velocity_limit`` above it would never trip."""


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """Limits and recovery of one station (``[station.safety]``; every field has a default).

    Attributes:
        q_min, q_max: hard joint limits (rad); default +-pi (a planar revolute joint of a
            cabled arm does not turn over). Beyond them: trip.
        soft_margin: width of the soft zone inside each hard limit (rad).
        soft_stiffness: the soft zone's spring (N m/rad) against going further out.
        soft_damping: its damping (N m s/rad), on outward speed only.
        torque_rate: largest torque change per second (N m/s) of any applied torque; default
            60 000 (60 N m per 1 ms step: the paper scenarios change by at most 45 N m a step).
        coordination_error: trip when ``max |e_i|`` exceeds this while coupled (rad).
        recovery: ``"latch"`` (stay held until an explicit re-arm) or ``"auto"`` (re-arm after
            ``backoff_s``, doubling each time, at most ``max_auto_rearms`` times, then latch).
        backoff_s: the first automatic back-off (s).
        backoff_factor: each later back-off is this many times the previous one (>= 1).
        max_auto_rearms: automatic re-arms allowed before the latch holds for good.
    """

    q_min: Vec2 = (-math.pi, -math.pi)
    q_max: Vec2 = (math.pi, math.pi)
    soft_margin: float = 0.2
    soft_stiffness: float = 200.0
    soft_damping: float = 20.0
    torque_rate: float = 60_000.0
    coordination_error: float = 1.0
    recovery: str = "latch"
    backoff_s: float = 0.5
    backoff_factor: float = 2.0
    max_auto_rearms: int = 3

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str) -> SafetyParams:
        """Parse a ``[station.safety]`` table; every field optional, every value checked."""
        names = set(cls.__dataclass_fields__)
        check_keys(table, names, where)
        d = cls()
        q_min = _vector(table, "q_min", where, d.q_min)
        q_max = _vector(table, "q_max", where, d.q_max)
        for i in range(2):
            if not q_min[i] < q_max[i]:
                raise ConfigError(join(where, "q_max"), f"joint {i + 1}: q_max must be above q_min ({q_min[i]:g})")
        margin = get_float(table, "soft_margin", where, default=d.soft_margin, min_value=0.0)
        if any(2.0 * margin >= q_max[i] - q_min[i] for i in range(2)):
            raise ConfigError(join(where, "soft_margin"), "leaves no room between the soft limits")
        return cls(
            q_min=q_min,
            q_max=q_max,
            soft_margin=margin,
            soft_stiffness=get_float(table, "soft_stiffness", where, default=d.soft_stiffness, min_value=0.0),
            soft_damping=get_float(table, "soft_damping", where, default=d.soft_damping, min_value=0.0),
            torque_rate=get_float(table, "torque_rate", where, default=d.torque_rate, min_value=1.0, max_value=1e7),
            coordination_error=get_float(
                table, "coordination_error", where, default=d.coordination_error, min_value=1e-3, max_value=math.pi
            ),  # fmt: skip
            recovery=get_str(table, "recovery", where, default=d.recovery, choices=RECOVERY),
            backoff_s=get_float(table, "backoff_s", where, default=d.backoff_s, min_value=0.01, max_value=600.0),
            backoff_factor=get_float(
                table, "backoff_factor", where, default=d.backoff_factor, min_value=1.0, max_value=10.0
            ),
            max_auto_rearms=get_int(
                table, "max_auto_rearms", where, default=d.max_auto_rearms, min_value=0, max_value=100
            ),
        )


def _vector(table: Mapping[str, Any], name: str, where: str, default: Vec2) -> Vec2:
    if name not in table:
        return default
    value = table[name]
    if isinstance(value, int | float) and not isinstance(value, bool):
        value = [value, value]
    if not isinstance(value, list) or len(value) != 2:
        raise ConfigError(join(where, name), "expected 2 numbers (one per joint) or one for both")
    v = get_vector({name: value}, name, where, length=2)
    return (v[0], v[1])


def max_gravity_torque(arm: ArmParams, steps: int = 72) -> Vec2:
    """The largest |g_i(q)| over every joint configuration (N m), from a grid of ``steps``^2."""
    worst = [0.0, 0.0]
    for i in range(steps):
        for j in range(steps):
            q = (2 * math.pi * i / steps, 2 * math.pi * j / steps)
            g = gravity_torque(arm.theta, q, arm.gravity)
            worst[0] = max(worst[0], abs(g[0]))
            worst[1] = max(worst[1], abs(g[1]))
    return (worst[0], worst[1])


def check_torque_limit(limit: Vec2, arm: ArmParams, where: str, *, margin: float = 1.2) -> None:
    """Refuse a torque limit the hold could not carry gravity with (``margin`` x the worst |g|)."""
    g = max_gravity_torque(arm)
    for i in range(2):
        if limit[i] < margin * g[i]:
            raise ConfigError(
                join(where, "torque_limit"),
                f"joint {i + 1}: {limit[i]:g} N m cannot hold the arm against gravity "
                f"(up to {g[i]:.1f} N m; need >= {margin * g[i]:.1f})",
            )


def check_velocity_limit(limit: Vec2, where: str) -> None:
    """Refuse a velocity limit of zero or beyond what the arm can do (:data:`MAX_JOINT_SPEED`)."""
    for i in range(2):
        if not 0.0 < limit[i] <= MAX_JOINT_SPEED:
            raise ConfigError(join(where, "velocity_limit"),
                              f"joint {i + 1}: must be in (0, {MAX_JOINT_SPEED:g}] rad/s, got {limit[i]:g}")  # fmt: skip


def position_violation(q: Vec2, p: SafetyParams) -> tuple[int, float, float] | None:
    """(joint index, position, the limit it passed) for the first joint beyond a hard limit."""
    for i in range(2):
        if q[i] < p.q_min[i]:
            return i, q[i], p.q_min[i]
        if q[i] > p.q_max[i]:
            return i, q[i], p.q_max[i]
    return None


def soft_limit_torque(q: Vec2, dq: Vec2, p: SafetyParams) -> Vec2 | None:
    """The soft zone's push back (N m), or None inside the soft limits (the usual case)."""
    out = [0.0, 0.0]
    inside = True
    for i in range(2):
        low, high = p.q_min[i] + p.soft_margin, p.q_max[i] - p.soft_margin
        if q[i] < low:
            inside = False
            out[i] = p.soft_stiffness * (low - q[i]) - p.soft_damping * min(dq[i], 0.0)
        elif q[i] > high:
            inside = False
            out[i] = -p.soft_stiffness * (q[i] - high) - p.soft_damping * max(dq[i], 0.0)
    return None if inside else (out[0], out[1])


def rate_limit(tau: Vec2, previous: Vec2 | None, max_step: float) -> Vec2:
    """``tau`` moved at most ``max_step`` (N m) per joint from ``previous`` (returned as is when within)."""
    if previous is None:
        return tau
    d0, d1 = tau[0] - previous[0], tau[1] - previous[1]
    if -max_step <= d0 <= max_step and -max_step <= d1 <= max_step:
        return tau
    return (previous[0] + max(-max_step, min(max_step, d0)), previous[1] + max(-max_step, min(max_step, d1)))


@dataclass(frozen=True, slots=True)
class Trip:
    """One reflex: when (station time, s), why, and the values that broke the limit."""

    t: float
    cause: str
    values: Mapping[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "cause": self.cause, **dict(self.values)}


@dataclass
class ReflexLatch:
    """The latch of a station's reflexes (owned by its coupling; mutable, one thread).

    ``trip`` latches; ``latched`` stays True until :meth:`rearm` (explicit), or, with
    ``recovery = "auto"``, until :meth:`auto_rearm_due` says the back-off has passed.
    """

    params: SafetyParams
    trips: list[Trip] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REFLEXES, 0))
    latched: bool = False
    auto_rearms: int = 0
    explicit_rearms: int = 0
    _tripped_at: float = 0.0
    keep: int = 100

    def trip(self, t: float, cause: str, **values: Any) -> bool:
        """Latch for ``cause`` (a new trip only when not latched already); True if new."""
        if self.latched:
            return False
        self.latched = True
        self._tripped_at = t
        self.counts[cause] += 1
        self.trips.append(Trip(t, cause, values))
        del self.trips[: -self.keep]
        return True

    def next_backoff(self) -> float | None:
        """The back-off before the next automatic re-arm (s), or None when none is allowed."""
        p = self.params
        if p.recovery != "auto" or self.auto_rearms >= p.max_auto_rearms:
            return None
        return p.backoff_s * p.backoff_factor**self.auto_rearms

    def auto_rearm_due(self, t: float) -> bool:
        """With automatic recovery: the back-off since the last trip has passed (then unlatches)."""
        if not self.latched:
            return False
        backoff = self.next_backoff()
        if backoff is None or t - self._tripped_at < backoff:
            return False
        self.latched = False
        self.auto_rearms += 1
        return True

    def rearm(self) -> bool:
        """Explicit re-arm (an operator's decision): unlatch; True if it was latched."""
        was = self.latched
        self.latched = False
        if was:
            self.explicit_rearms += 1
        return was

    def stats(self) -> dict[str, Any]:
        return {
            "latched": self.latched,
            "trips": dict(self.counts),
            "last_trips": [tr.as_dict() for tr in self.trips[-5:]],
            "auto_rearms": self.auto_rearms,
            "explicit_rearms": self.explicit_rearms,
            "recovery": self.params.recovery,
        }
