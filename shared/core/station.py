"""What both sans-I/O stations share: the step skeleton, the coupled torque, the model plant.

A station owns a plant (its arm's physics), a law and a :class:`PeerCoupling`. Per tick,
:meth:`Station.step` books what arrived, brings the plant to time ``t`` after missed ticks,
advances the coupling state machine, computes the torques (law blended with the safe hold,
plus the side's own extra torque: the operator on the local side), steps the plant and
returns one immutable :class:`StepResult`: what the egress line releases (with the delay
drawn for each), the trace row, and which received samples were accepted as new. That
record is the station's only door: a daemon or simulator reads nothing else of it while it
runs (the counters, :meth:`PeerCoupling.stats`, belong to whoever calls ``step``).
Subclasses say what differs:
their side, plant, extra torque and trace row (:mod:`teleop.local_station.station`,
:mod:`teleop.remote_station.station`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar, NamedTuple, Protocol

from teleop.shared.core.coupling import PeerCoupling, coupling_from_scenario
from teleop.shared.core.safety import rate_limit, soft_limit_torque
from teleop.shared.core.scenario import Scenario, SideParams
from teleop.shared.core.trace import Schema
from teleop.shared.model.arm import ArmParams, Vec2, integrate
from teleop.shared.model.laws import Law, LawOutput, hold_torque, saturate
from teleop.shared.protocol.wire import StateMsg

MAX_CATCH_UP = 200  # plant steps per call when ticks were missed (0.2 s at 1 kHz)
ZERO: Vec2 = (0.0, 0.0)


class StepResult(NamedTuple):
    """What one :meth:`Station.step` did, for the caller to act on (immutable; a named tuple
    because one is built every tick and costs a third of a frozen dataclass).

    Attributes:
        outbox: the states to publish now (released by the egress delay line).
        configured_delays: for each of ``outbox``, the emulated delay the channel drew (s).
        row: this tick's trace row, laid out by the station's ``schema``.
        accepted: ``(index into the inbox, t_release)`` of each received sample the link
            accepted as new (a replay, duplicate, stale or rejected message is not here: it
            was counted, and must not be timed).
    """

    outbox: tuple[StateMsg, ...]
    configured_delays: tuple[float, ...]
    row: tuple[float, ...]
    accepted: tuple[tuple[int, float], ...]


def blend(alpha: float, law: Vec2, hold: Vec2) -> Vec2:
    """alpha * law + (1 - alpha) * hold, per joint (N m)."""
    if alpha >= 1.0:
        return law
    return (alpha * law[0] + (1.0 - alpha) * hold[0], alpha * law[1] + (1.0 - alpha) * hold[1])


def finite2(v: Vec2) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1])


def coupled_torque(
    c: PeerCoupling, law: Law, side: SideParams, q: Vec2, dq: Vec2, alpha: float, w0: Vec2
) -> tuple[Vec2, LawOutput, Vec2, float]:
    """This tick's joint torque (N m) from the law blended with the safe hold by ``alpha``.

    Returns ``(tau, law output, e, alpha)``: ``tau`` saturated at the side's torque limit;
    ``e = q_peer - q`` (rad, zero when the law is not used). A non-finite law input (e, de,
    nominal disturbance w0) or output counts a fault (:meth:`PeerCoupling.fault`, which drops
    to hold) and the tick uses the hold torque, with ``alpha`` returned as 0.
    """
    e: Vec2 = ZERO
    if alpha > 0.0:
        e = (c.peer_q[0] - q[0], c.peer_q[1] - q[1])
        de = (c.peer_dq[0] - dq[0], c.peer_dq[1] - dq[1])
        if finite2(e) and finite2(de) and finite2(w0):
            hold = (
                ZERO
                if alpha >= 1.0
                else hold_torque(side.theta0, q, dq, damping=c.params.hold_damping, gravity=side.arm.gravity)
            )
            out = law.step(q, dq, e, de, w0)
            tau = saturate(blend(alpha, out.tau, hold), side.torque_limit)
            if finite2(tau):
                return tau, out, e, alpha
        c.fault()  # never feed a non-finite value on: hold
        e = ZERO
    hold = hold_torque(side.theta0, q, dq, damping=c.params.hold_damping, gravity=side.arm.gravity)
    if not finite2(hold):  # the own state itself is not finite
        if alpha <= 0.0:
            c.fault()
        hold = ZERO
    return saturate(hold, side.torque_limit), LawOutput(hold, dq, False), e, 0.0


class Plant(Protocol):
    """An arm's physics: joint state, one step under a net joint torque, contact."""

    @property
    def q(self) -> Vec2: ...
    @property
    def dq(self) -> Vec2: ...
    @property
    def contact_force(self) -> Vec2: ...
    @property
    def tau_e(self) -> Vec2: ...

    def step(self, tau: Vec2, dt: float) -> None: ...


def plant_failed(plant: Plant) -> bool:
    """The last step left a non-finite state, or a model plant had to stop a blown-up step."""
    return getattr(plant, "diverged", False) or not (finite2(plant.q) and finite2(plant.dq))


class ModelPlant:
    """The Euler-Lagrange model integrated by semi-implicit Euler; no environment (tau_e = 0).

    A step whose result is not finite (the model blew up) keeps the last good position, stops
    the arm (zero velocity) and sets ``diverged`` for the station to count as a fault.
    """

    def __init__(self, arm: ArmParams, q0: Vec2, dq0: Vec2) -> None:
        self.arm = arm
        self.q, self.dq = q0, dq0
        self.contact_force: Vec2 = ZERO
        self.tau_e: Vec2 = ZERO
        self.diverged = False

    def step(self, tau: Vec2, dt: float) -> None:
        q, dq = integrate(self.arm, self.q, self.dq, tau, dt)
        self.diverged = not (finite2(q) and finite2(dq))
        if self.diverged:
            self.dq = ZERO
        else:
            self.q, self.dq = q, dq


class Station:
    """The tick of one station; subclasses set ``side_name``, ``schema`` and the hooks.

    Args:
        scenario: the parsed scenario.
        coupling: receive/egress/state machine of this side.
        dt: tick period and plant step (s).
    """

    side_name: ClassVar[str]
    schema: ClassVar[Schema]

    def __init__(self, scenario: Scenario, coupling: PeerCoupling, *, dt: float) -> None:
        self.scenario = scenario
        self.side: SideParams = scenario.local if self.side_name == "local" else scenario.remote
        self.law = scenario.make_law(self.side_name)
        self.coupling = coupling
        self.dt = dt
        self.plant: Plant = self._make_plant()
        self.t_last: float | None = None
        side = self.side
        # the last applied torque, for the rate limit: before the first step, the hold at q0
        self._tau_prev: Vec2 | None = saturate(
            hold_torque(side.theta0, side.q0, side.dq0, damping=coupling.params.hold_damping, gravity=side.arm.gravity),
            side.torque_limit,
        )
        self._max_step = coupling.safety.torque_rate * dt  # N m per step

    @classmethod
    def from_scenario(cls, scenario: Scenario, *, epoch: int, dt: float | None = None) -> Any:
        """The station of a scenario, its egress line seeded from the scenario seed."""
        step = scenario.dt if dt is None else dt
        return cls(scenario, coupling_from_scenario(scenario, cls.side_name, epoch=epoch, dt=step), dt=step)

    @property
    def q(self) -> Vec2:
        return self.plant.q

    @property
    def dq(self) -> Vec2:
        return self.plant.dq

    # hooks ------------------------------------------------------------------------------------
    def _make_plant(self) -> Plant:
        side = self.side
        return ModelPlant(side.arm, side.q0, side.dq0)

    def _extra(self, t: float, q: Vec2, dq: Vec2, s: Vec2) -> tuple[Vec2, Vec2 | None]:
        """A side's own torque on its arm (N m) and the set-point behind it (rad or None)."""
        return ZERO, None

    def _row(self, t: float, q: Vec2, dq: Vec2, e: Vec2, tau: Vec2, out: LawOutput, extra: Vec2,
             target: Vec2 | None, w: Vec2, alpha: float) -> tuple[float, ...]:  # fmt: skip
        raise NotImplementedError

    # the tick ---------------------------------------------------------------------------------
    def _forces(
        self, t: float, q: Vec2, dq: Vec2, alpha: float
    ) -> tuple[Vec2, LawOutput, Vec2, float, Vec2, Vec2 | None, Vec2]:
        """The torques of one step at time t: ``(tau, law output, e, alpha, extra, set-point, w)``."""
        c, sc, side = self.coupling, self.scenario, self.side_name
        tau, out, e, alpha = coupled_torque(c, self.law, self.side, q, dq, alpha, sc.disturbance.nominal(side, t))
        soft = soft_limit_torque(q, dq, c.safety)  # None inside the soft limits (the usual case)
        if soft is not None:
            tau = (tau[0] + soft[0], tau[1] + soft[1])
        tau = saturate(rate_limit(tau, self._tau_prev, self._max_step), self.side.torque_limit)
        self._tau_prev = tau
        extra, target = self._extra(t, q, dq, out.s)
        w = sc.disturbance.on(side, t)
        if not (finite2(extra) and finite2(w)):  # operator model or disturbance: count, leave it out
            c.fault()
            extra = extra if finite2(extra) else ZERO
            w = w if finite2(w) else ZERO
        return tau, out, e, alpha, extra, target, w

    def _catch_up(self, t_last: float, n: int, *, stalled: bool) -> None:
        """Integrate the ``n`` plant steps of missed ticks, before this tick samples the arm.

        The arm's own servo loop is taken to have kept running: each missed tick's torque is
        evaluated at its own time and state, with the coupling frozen as it was (same blend
        weight, the last peer sample), as a station whose controller runs on its own real-time
        hardware would do while the network side is late. (Holding one torque over a gap of
        tens of milliseconds makes the stiff finite-time laws diverge.) After a gap longer than
        ``link_timeout`` (this station stalled) the missed steps use the safe hold instead.
        """
        plant = self.plant
        alpha = 0.0 if stalled else self.coupling.alpha
        for j in range(1, n + 1):
            tau, _, _, alpha, extra, _, w = self._forces(t_last + j * self.dt, plant.q, plant.dq, alpha)
            plant.step((tau[0] + extra[0] + w[0], tau[1] + extra[1] + w[1]), self.dt)
            if plant_failed(plant):
                self.coupling.fault()
                break

    def step(self, t: float, inbox: Sequence[bytes | StateMsg], *, peer_alive: bool = True,
             rearm: bool = False) -> StepResult:  # fmt: skip
        """One tick at time t (s).

        Args:
            t: station time (s).
            inbox: what arrived since the last tick: wire payloads (bytes) or decoded states.
            peer_alive: False once the peer's liveliness token has vanished (hold at once).
            rearm: an operator's explicit re-arm after a reflex (:meth:`PeerCoupling.rearm`).

        After missed ticks (``t`` more than one period after the last call) the arm is first
        brought to time ``t`` (:meth:`_catch_up`, at most ``MAX_CATCH_UP`` steps in all), so the
        state sampled, traced and sent at ``t`` is the arm's state at ``t``.
        """
        c = self.coupling
        if rearm:
            c.rearm()
        accepted = c.receive(t, inbox)
        steps = 1 if self.t_last is None else max(1, min(MAX_CATCH_UP, round((t - self.t_last) / self.dt)))
        if steps > 1:  # missed ticks: bring the arm to time t first, so what we sample and send is q(t)
            t_last = self.t_last
            assert t_last is not None
            self._catch_up(t - steps * self.dt, steps - 1, stalled=t - t_last > c.params.link_timeout)
        self.t_last = t
        plant = self.plant
        q, dq = plant.q, plant.dq
        alpha = c.update(t, q, dq, peer_alive=peer_alive)
        tau, out, e, alpha, extra, target, w = self._forces(t, q, dq, alpha)
        plant.step((tau[0] + extra[0] + w[0], tau[1] + extra[1] + w[1]), self.dt)
        if plant_failed(plant):  # the plant blew up: hold
            c.fault()
        row = self._row(t, q, dq, e, tau, out, extra, target, w, alpha)
        outbox, delays = c.send(t, q, dq)
        return StepResult(outbox, delays, row, tuple(accepted))
