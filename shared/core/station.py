"""What both sans-I/O stations share: the step skeleton, the coupled torque, the model plant.

A station owns a plant, a law and a :class:`PeerCoupling`; :meth:`Station.step` runs one tick and
returns one immutable :class:`StepResult`, the station's only door (docs/ARCHITECTURE.md). The
subclasses (:mod:`teleop.local_station.station`, :mod:`teleop.remote_station.station`) say what
differs: their side, plant, extra torque and trace row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np
from teleop.shared.core.coupling import PeerCoupling, coupling_from_scenario
from teleop.shared.core.scenario import Scenario, SideParams
from teleop.shared.core.trace import Schema
from teleop.shared.model import kernel
from teleop.shared.model.chain import ChainModel, JointVec
from teleop.shared.model.laws import HoldLaw, LawOutput, law_gains, saturate
from teleop.shared.protocol.wire import StateMsg

MAX_CATCH_UP = kernel.MAX_CATCH_UP  # plant steps per call when ticks were missed (0.2 s at 1 kHz)


class StepResult(NamedTuple):
    """What one :meth:`Station.step` did (a named tuple: one is built every tick, a third of a frozen
    dataclass's cost): the states to publish now, the emulated delay (s) drawn for each, this
    tick's trace row (the station's ``schema``), and ``(index into the inbox, t_release)`` of each
    received sample the link accepted as new (nothing else may be timed)."""

    outbox: tuple[StateMsg, ...]
    configured_delays: tuple[float, ...]
    row: tuple[float, ...]
    accepted: tuple[tuple[int, float], ...]


def finite(v: JointVec) -> bool:
    """Every entry finite (a finite sum says so at once; an overflowing one is looked at entry by entry)."""
    total = sum(v)
    return total - total == 0.0 or all(map(math.isfinite, v))


class Plant(Protocol):
    """An arm's physics: joint state, one step under a net joint torque, contact."""

    @property
    def q(self) -> JointVec: ...
    @property
    def dq(self) -> JointVec: ...
    @property
    def contact_force(self) -> tuple[float, float]: ...
    @property
    def tau_e(self) -> JointVec: ...

    def step(self, tau: JointVec, dt: float) -> None: ...


def plant_failed(plant: Plant) -> bool:
    """The last step left a non-finite state, or a model plant had to stop a blown-up step."""
    return getattr(plant, "diverged", False) or not (finite(plant.q) and finite(plant.dq))


class ModelPlant:
    """The chain model by semi-implicit Euler (the kernel's ``plant_step``), no environment (tau_e = 0).
    A step that is not finite keeps the last good position, stops the arm and sets ``diverged`` (a fault)."""

    def __init__(self, arm: ChainModel, q0: JointVec, dq0: JointVec) -> None:
        n = arm.n
        if len(q0) != n or len(dq0) != n:
            raise ValueError(f"ModelPlant: q0 and dq0 must have {n} entries, got {len(q0)} and {len(dq0)}")
        self.arm = arm
        self.n = n
        self.contact_force: tuple[float, float] = (0.0, 0.0)
        self.tau_e: JointVec = (0.0,) * n
        self.diverged = False
        self._plant = kernel.pack_plant(arm)
        self._x = np.zeros(6 * n)  # [q, dq, ...]: the state lives here between steps
        self._x[: 2 * n] = (*q0, *dq0)
        self._tau = np.zeros(n)
        self.q: JointVec = tuple(self._x[:n].tolist())
        self.dq: JointVec = tuple(self._x[n : 2 * n].tolist())

    def step(self, tau: JointVec, dt: float) -> None:
        n, x = self.n, self._x
        self._tau[:] = tau
        kernel.plant_step(self._plant, x, self._tau, dt)
        v = x[: 2 * n].tolist()
        q, dq = tuple(v[:n]), tuple(v[n:])
        self.diverged = not (finite(q) and finite(dq))
        if self.diverged:  # keep the last good position, stop the arm
            self.dq = (0.0,) * n
            x[:n] = self.q
            x[n : 2 * n] = 0.0
        else:
            self.q, self.dq = q, dq


def _net(tau: JointVec, extra: JointVec, w: JointVec) -> JointVec:
    """tau + extra + w per joint (N m), summed left to right."""
    return tuple([a + b + c for a, b, c in zip(tau, extra, w, strict=True)])


def pack_torque_path(coupling: PeerCoupling, side: SideParams, dt: float) -> tuple[HoldLaw, np.ndarray, JointVec]:
    """A station's hold law, its limits packed for :func:`kernel.coupled` (the rate limit per step of
    ``dt`` s) and the applied torque before the first step (N m: the saturated hold at q0)."""
    safety = coupling.safety
    hold = HoldLaw(side.theta0, coupling.params.hold_damping, side.arm.gravity)
    packed = kernel.pack_safety(
        safety.q_min, safety.q_max, side.torque_limit, soft_margin=safety.soft_margin,
        soft_stiffness=safety.soft_stiffness, soft_damping=safety.soft_damping, max_step=safety.torque_rate * dt,
    )  # fmt: skip
    return hold, packed, saturate(hold.torque(side.q0, side.dq0), side.torque_limit)


class Station:
    """The tick of one station (``dt``: tick period and plant step, s); subclasses set ``side_name``,
    ``schema_for`` and the hooks."""

    side_name: ClassVar[str]
    schema: Schema
    """The trace row's layout for this station's arm (:meth:`schema_for`); set per instance."""

    @staticmethod
    def schema_for(n: int) -> Schema:
        """The trace row's layout for an arm of n joints (subclasses say it)."""
        raise NotImplementedError

    def __init__(self, scenario: Scenario, coupling: PeerCoupling, *, dt: float) -> None:
        kernel.warm()  # every entry point loaded (or compiled) now: no tick loads code
        self.scenario = scenario
        self.side: SideParams = scenario.side(self.side_name)
        self.dof = self.side.dof
        self.schema = self.schema_for(self.dof)
        if coupling.dof != self.dof:
            raise ValueError(
                f"{self.side_name} station: the coupling expects {coupling.dof} joints, the arm has {self.dof}"
            )
        self.law = scenario.make_law(self.side_name)
        self.coupling = coupling
        self.dt = dt
        self.plant: Plant = self._make_plant()
        self.t_last: float | None = None
        n = self.dof
        self._zero: JointVec = (0.0,) * n
        # the kernel's arrays (kernel.coupled), packed once: the law's and the hold's gains, the limits
        self.hold_law, self._safety, tau0 = pack_torque_path(coupling, self.side, dt)
        self._gains = law_gains(self.law)
        self._hold = self.hold_law.packed.gains
        self._x = np.zeros(6 * n)  # [q, dq, peer_q, peer_dq, w0, the last applied torque]
        self._x[5 * n :] = tau0
        self._out = np.zeros(3 * n + 3)

    @classmethod
    def from_scenario(cls, scenario: Scenario, *, epoch: int, dt: float | None = None) -> Any:
        """The station of a scenario, its egress line seeded from the scenario seed."""
        step = scenario.dt if dt is None else dt
        return cls(scenario, coupling_from_scenario(scenario, cls.side_name, epoch=epoch, dt=step), dt=step)

    # hooks ------------------------------------------------------------------------------------
    def _make_plant(self) -> Plant:
        side = self.side
        return ModelPlant(side.arm, side.q0, side.dq0)

    def _extra(self, t: float, q: JointVec, dq: JointVec, s: JointVec) -> tuple[JointVec, JointVec | None]:
        """A side's own torque on its arm (N m) and the set-point behind it (rad or None)."""
        return self._zero, None

    def _row(self, t: float, q: JointVec, dq: JointVec, e: JointVec, tau: JointVec, out: LawOutput, extra: JointVec,
             target: JointVec | None, w: JointVec, alpha: float) -> tuple[float, ...]:  # fmt: skip
        raise NotImplementedError

    # the tick ---------------------------------------------------------------------------------
    def applied_torque(
        self, q: JointVec, dq: JointVec, alpha: float, w0: JointVec
    ) -> tuple[JointVec, LawOutput, JointVec, float]:
        """This tick's applied torque (N m), one :func:`kernel.coupled` call: the law blended with the hold
        by ``alpha``, soft limits, rate limit, saturation. Returns ``(tau, law output, e = q_peer - q
        (rad), alpha)``; a non-finite law input or output is a fault (hold; alpha 0, ``s`` = q')."""
        c, n, x, out = self.coupling, self.dof, self._x, self._out
        x[: 5 * n] = (*q, *dq, *c.peer_q, *c.peer_dq, *w0)
        kernel.coupled(self._gains, self._hold, self._safety, x, alpha, out)
        v = out.tolist()
        if v[3 * n + 2]:
            c.fault()  # never feed a non-finite value on: hold
        tau = tuple(v[:n])
        return tau, LawOutput(tau, tuple(v[n : 2 * n]), v[3 * n] != 0.0), tuple(v[2 * n : 3 * n]), v[3 * n + 1]

    def _forces(
        self, t: float, q: JointVec, dq: JointVec, alpha: float
    ) -> tuple[JointVec, LawOutput, JointVec, float, JointVec, JointVec | None, JointVec]:
        """The torques of one step at time t: ``(tau, law output, e, alpha, extra, set-point, w)``."""
        c, sc, side = self.coupling, self.scenario, self.side_name
        n = self.dof
        tau, out, e, alpha = self.applied_torque(q, dq, alpha, sc.disturbance.nominal(side, t, n))
        extra, target = self._extra(t, q, dq, out.s)
        w = sc.disturbance.on(side, t, n)
        if not (finite(extra) and finite(w)):  # operator model or disturbance: count, leave it out
            c.fault()
            extra = extra if finite(extra) else self._zero
            w = w if finite(w) else self._zero
        return tau, out, e, alpha, extra, target, w

    def _catch_up(self, t: float, missed: int, *, peer_alive: bool) -> None:
        """Run the ``missed`` ticks before t, oldest first, before this tick samples the arm.

        The arm's own servo loop kept running (holding one torque over tens of ms makes the stiff
        finite-time laws diverge): each missed tick is the whole step at its own time and state, the
        state machine, its watchdog and reflexes included, on what had arrived before the gap (so a
        gap beyond ``link_timeout`` holds as it should), without a row or a send.
        """
        plant, c = self.plant, self.coupling
        for j in range(missed, 0, -1):
            tj = t - j * self.dt
            q, dq = plant.q, plant.dq
            alpha = c.update(tj, q, dq, peer_alive=peer_alive)
            tau, _, _, alpha, extra, _, w = self._forces(tj, q, dq, alpha)
            plant.step(_net(tau, extra, w), self.dt)
            if plant_failed(plant):
                c.fault()

    def step(self, t: float, inbox: Sequence[bytes | StateMsg], *, peer_alive: bool = True,
             rearm: bool = False) -> StepResult:  # fmt: skip
        """One tick at station time t (s) on what arrived since the last (wire bytes or decoded states).

        ``peer_alive``: False once the peer's liveliness token vanished; ``rearm``: an operator's
        re-arm (:meth:`PeerCoupling.rearm`). After missed ticks the missed ones run first
        (:meth:`_catch_up`, at most ``MAX_CATCH_UP`` steps in all), so what is traced and sent is q(t).
        """
        c = self.coupling
        if rearm:
            c.rearm()
        t_last = self.t_last
        steps = 1 if t_last is None else max(1, min(MAX_CATCH_UP, math.floor((t - t_last) / self.dt + 0.5)))
        if t_last is not None and t - t_last > c.params.link_timeout:  # the station itself did not run
            c.stalls += 1
            c._enter_hold("stall")
            c._t_prev = None  # booked once: the first missed tick's update does not count it again
        if steps > 1:  # missed ticks: bring the arm to time t first, to sample q(t)
            self._catch_up(t, steps - 1, peer_alive=peer_alive)
        accepted = c.receive(t, inbox)
        self.t_last = t
        plant = self.plant
        q, dq = plant.q, plant.dq
        alpha = c.update(t, q, dq, peer_alive=peer_alive)
        tau, out, e, alpha, extra, target, w = self._forces(t, q, dq, alpha)
        plant.step(_net(tau, extra, w), self.dt)
        if plant_failed(plant):  # the plant blew up: hold
            c.fault()
        row = self._row(t, q, dq, e, tau, out, extra, target, w, alpha)
        outbox, delays = c.send(t, q, dq)
        return StepResult(outbox, delays, row, tuple(accepted))
