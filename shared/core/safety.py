"""The safety layer under every law: limits, reflexes that latch, a hold that is safe (docs/SAFETY.md).

Pure and I/O-free; :class:`teleop.shared.core.coupling.PeerCoupling` trips the reflexes
(``position``, ``velocity``, ``coordination``, ``fault``: :data:`REFLEXES`) into a
:class:`ReflexLatch`, which holds until an explicit re-arm or, with ``recovery = "auto"``, a back-off
that grows with each trip. The torque limits that never trip (saturation, ``torque_rate``, the soft
zone ``soft_margin`` inside the hard limits) are applied in the kernel (``kernel.coupled``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from teleop.shared.config import ConfigError, check, field_spec, join
from teleop.shared.model.chain import ChainModel, JointVec, theta_parts

REFLEXES = ("position", "velocity", "coordination", "fault")
RECOVERY = ("latch", "auto")
MAX_JOINT_SPEED = 30.0
"""rad/s: beyond what the arms of this project can do (the fastest joint of the paper
scenarios moves at 2.2 rad/s); a ``velocity_limit`` above it would never trip."""


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """Limits and recovery of one station (``[station.safety]``; every field has a default)."""

    q_min: JointVec = field_spec((-math.pi,), unit="rad", broadcast=True, help="hard joint limits (a planar "
        "revolute joint of a cabled arm does not turn over); beyond them: trip; one number for every joint or "
        "one per joint")  # fmt: skip
    q_max: JointVec = field_spec((math.pi,), unit="rad", broadcast=True, help="see q_min")
    soft_margin: float = field_spec(0.2, unit="rad", ge=0.0, help="width of the soft zone inside each hard limit")
    soft_stiffness: float = field_spec(200.0, unit="N m/rad", ge=0.0, help="the soft zone's spring against going "
        "further out")  # fmt: skip
    soft_damping: float = field_spec(20.0, unit="N m s/rad", ge=0.0, help="its damping, on outward speed only")
    torque_rate: float = field_spec(60_000.0, unit="N m/s", ge=1.0, le=1e7, help="largest change per second of any "
        "applied torque (60 N m per 1 ms step: the paper scenarios change by at most 45 N m a step)")  # fmt: skip
    coordination_error: float = field_spec(1.0, unit="rad", ge=1e-3, le=math.pi, help="trip when max |e_i| exceeds "
        "this while coupled")  # fmt: skip
    recovery: str = field_spec("latch", choices=RECOVERY, help="stay held until an explicit re-arm, or re-arm "
        "after backoff_s, doubling each time, at most max_auto_rearms times, then latch")  # fmt: skip
    backoff_s: float = field_spec(0.5, unit="s", ge=0.01, le=600.0, help="the first automatic back-off")
    backoff_factor: float = field_spec(2.0, ge=1.0, le=10.0, help="each later back-off is this many times the "
        "previous one")  # fmt: skip
    max_auto_rearms: int = field_spec(3, ge=0, le=100, help="automatic re-arms allowed before the latch holds "
        "for good")  # fmt: skip
    max_sample_age: float = field_spec(0.1, unit="s", ge=1e-3, le=10.0, help="a peer state older than this when it "
        "arrived (beyond the delay it was sent with; offset-corrected) is refused, too_old_at_arrival: the station "
        "holds rather than couple on it (0.1 s: twice link_timeout)")  # fmt: skip

    def __post_init__(self) -> None:
        check(self)
        for name in ("q_min", "q_max"):
            if not getattr(self, name):
                raise ConfigError(name, "expected one number, or one per joint; got none")
        if len(self.q_min) != len(self.q_max) and 1 not in (len(self.q_min), len(self.q_max)):
            raise ConfigError("q_max", f"has {len(self.q_max)} entries, q_min {len(self.q_min)}")
        n = max(len(self.q_min), len(self.q_max))
        lo, hi = fit_joints(self.q_min, n, "q_min"), fit_joints(self.q_max, n, "q_max")
        for i in range(n):
            if not lo[i] < hi[i]:
                raise ConfigError("q_max", f"joint {i + 1}: q_max must be above q_min ({lo[i]:g})")
        if any(2.0 * self.soft_margin >= hi[i] - lo[i] for i in range(n)):
            raise ConfigError("soft_margin", "leaves no room between the soft limits")

    def for_joints(self, n: int) -> SafetyParams:
        """These limits for an arm of n joints: a one-number limit applies to every joint; any
        other length than n is a :class:`ConfigError` naming the field."""
        lo, hi = fit_joints(self.q_min, n, "q_min"), fit_joints(self.q_max, n, "q_max")
        return self if (lo, hi) == (self.q_min, self.q_max) else replace(self, q_min=lo, q_max=hi)


def fit_joints(value: JointVec, n: int, name: str) -> JointVec:
    """``value`` as a vector of n joints: one number applies to every joint; another length than n
    is a :class:`ConfigError` naming ``name``."""
    if len(value) == n:
        return value
    if len(value) == 1:
        return value * n
    raise ConfigError(name, f"expected {n} numbers (one per joint of the {n}-joint arm) or one, got {len(value)}")


def max_gravity_torque(arm: ChainModel) -> JointVec:
    """The largest |g_i(q)| over every configuration (N m): ``gravity * (a_i + ... + a_n)``, reached at
    q = 0 (g_i = gravity * sum_{k >= i} a_k cos(phi_k), every first moment a_k > 0)."""
    _, _, a = theta_parts(arm.theta, arm.n)
    out, acc = [0.0] * arm.n, 0.0
    for k in range(arm.n - 1, -1, -1):
        acc += arm.gravity * float(a[k])
        out[k] = acc
    return tuple(out)


def check_torque_limit(limit: JointVec, arm: ChainModel, where: str, *, margin: float = 1.2) -> None:
    """Refuse a torque limit the hold could not carry gravity with (``margin`` x the worst |g|)."""
    g = max_gravity_torque(arm)
    for i in range(arm.n):
        if limit[i] < margin * g[i]:
            raise ConfigError(
                join(where, "torque_limit"),
                f"joint {i + 1}: {limit[i]:g} N m cannot hold the arm against gravity "
                f"(up to {g[i]:.3g} N m; need >= {margin * g[i]:.3g})",
            )


def position_violation(q: JointVec, p: SafetyParams) -> tuple[int, float, float] | None:
    """(joint index, position, the limit it passed) for the first joint beyond a hard limit
    (``p`` sized for the arm, :meth:`SafetyParams.for_joints`)."""
    for i, (v, lo, hi) in enumerate(zip(q, p.q_min, p.q_max, strict=True)):
        if v < lo:
            return i, v, lo
        if v > hi:
            return i, v, hi
    return None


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
    """The latch of a station's reflexes (owned by its coupling; mutable, one thread): ``trip`` latches
    until :meth:`rearm`, or, with ``recovery = "auto"``, until :meth:`auto_rearm_due`."""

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
