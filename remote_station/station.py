"""The remote station as a sans-I/O object: remote arm (pymunk world or model) and its law.

``RemoteStation.step(t, inbox) -> outbox`` books the local states that arrived, runs the
law on e_r = q_l(t - T_l) - q_r, and advances the remote arm under
M q'' + C q' + g = tau_r - tau_e + w_r (eq. 1). By default the arm lives in a pymunk
world with a wall (:mod:`remote_station.world`), where tau_e comes from real contact;
``remote_physics = "model"`` integrates the Euler-Lagrange model instead (no wall).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

from local_station.station import MAX_CATCH_UP, coupled_torque, finite2
from shared.arm import ArmParams, Vec2, integrate
from shared.control import LawOutput
from shared.coupling import PeerCoupling, coupling_from_scenario
from shared.scenario import Scenario
from shared.trace import Schema
from shared.wire import StateMsg

REMOTE_SCHEMA: Schema = (
    ("t", 1),
    ("q_r", 2),
    ("dq_r", 2),
    ("e_r", 2),
    ("tau_r", 2),
    ("tau_e", 2),
    ("f_contact", 2),
    ("w_r", 2),
    ("s_r", 2),
    ("q_l_seen", 2),
    ("delay_r", 1),
    ("mode_r", 1),
    ("alpha_r", 1),
)


class RemotePlant(Protocol):
    """The remote arm's physics: joint state, one step under a joint torque, contact."""

    @property
    def q(self) -> Vec2: ...
    @property
    def dq(self) -> Vec2: ...
    @property
    def contact_force(self) -> Vec2: ...
    @property
    def tau_e(self) -> Vec2: ...

    def step(self, tau: Vec2, dt: float) -> None: ...


class ModelPlant:
    """The Euler-Lagrange model integrated by semi-implicit Euler; no environment (tau_e = 0)."""

    def __init__(self, arm: ArmParams, q0: Vec2, dq0: Vec2) -> None:
        self.arm = arm
        self.q, self.dq = q0, dq0
        self.contact_force: Vec2 = (0.0, 0.0)
        self.tau_e: Vec2 = (0.0, 0.0)

    def step(self, tau: Vec2, dt: float) -> None:
        self.q, self.dq = integrate(self.arm, self.q, self.dq, tau, dt)


def make_plant(scenario: Scenario) -> RemotePlant:
    """The plant named by ``scenario.remote_physics`` (``"pymunk"`` or ``"model"``)."""
    side = scenario.remote
    if scenario.remote_physics == "model":
        return ModelPlant(side.arm, side.q0, side.dq0)
    from remote_station.world import ArmWorld, WallParams, WorldParams

    wall = None
    if scenario.wall is not None:
        wall = WallParams(x=scenario.wall.x, friction=scenario.wall.friction, elasticity=scenario.wall.elasticity)
    return ArmWorld(side.arm, side.q0, side.dq0, params=WorldParams(wall=wall))


class RemoteStation:
    """Remote arm + law, advanced by :meth:`step`.

    Args:
        scenario: the parsed scenario.
        coupling: receive/egress/state machine (egress = remote_to_local).
        dt: tick period and plant step (s).
    """

    schema = REMOTE_SCHEMA

    def __init__(self, scenario: Scenario, coupling: PeerCoupling, *, dt: float) -> None:
        self.scenario = scenario
        self.side = scenario.remote
        self.law = scenario.make_law("remote")
        self.coupling = coupling
        self.dt = dt
        self.plant = make_plant(scenario)
        self.t_last: float | None = None
        self.row: tuple[float, ...] = ()

    @classmethod
    def from_scenario(cls, scenario: Scenario, *, epoch: int, dt: float | None = None) -> RemoteStation:
        """The station of a scenario, its egress line seeded from the scenario seed."""
        step = scenario.dt if dt is None else dt
        return cls(scenario, coupling_from_scenario(scenario, "remote", epoch=epoch, dt=step), dt=step)

    @property
    def q(self) -> Vec2:
        return self.plant.q

    @property
    def dq(self) -> Vec2:
        return self.plant.dq

    def _forces(self, t: float, q: Vec2, dq: Vec2, alpha: float) -> tuple[Vec2, LawOutput, Vec2, float, Vec2]:
        """The torques of one step at time t: ``(tau, law output, e, alpha, w)``."""
        c, sc = self.coupling, self.scenario
        tau, out, e, alpha = coupled_torque(c, self.law, self.side, q, dq, alpha, sc.disturbance.nominal("remote", t))
        w = sc.disturbance.on("remote", t)
        if not finite2(w):
            c.fault()
            w = (0.0, 0.0)
        return tau, out, e, alpha, w

    def _catch_up(self, t_last: float, n: int, *, stalled: bool) -> None:
        """Step the plant over the ``n`` missed ticks, before this tick samples the arm: each
        with its own torque, the coupling frozen as it was, or the safe hold after a stall
        (see :meth:`local_station.station.LocalStation._catch_up`)."""
        plant = self.plant
        alpha = 0.0 if stalled else self.coupling.alpha
        for j in range(1, n + 1):
            tau, _, _, alpha, w = self._forces(t_last + j * self.dt, plant.q, plant.dq, alpha)
            plant.step((tau[0] + w[0], tau[1] + w[1]), self.dt)

    def step(self, t: float, inbox: Iterable[bytes | StateMsg]) -> list[StateMsg]:
        """One tick at time t (s): returns the states to publish now (catch-up as for the local)."""
        c = self.coupling
        c.receive(t, inbox)
        plant = self.plant
        steps = 1 if self.t_last is None else max(1, min(MAX_CATCH_UP, round((t - self.t_last) / self.dt)))
        if steps > 1:  # missed ticks: bring the arm to time t first, so what we sample and send is q(t)
            t_last = self.t_last
            assert t_last is not None
            self._catch_up(t - steps * self.dt, steps - 1, stalled=t - t_last > c.params.link_timeout)
        self.t_last = t
        q, dq = plant.q, plant.dq
        alpha = c.update(t, q, dq)
        tau, out, e, alpha, w = self._forces(t, q, dq, alpha)
        plant.step((tau[0] + w[0], tau[1] + w[1]), self.dt)
        if not (finite2(plant.q) and finite2(plant.dq)):
            c.fault()
        f, tau_e = plant.contact_force, plant.tau_e
        self.row = (
            t,
            q[0],
            q[1],
            dq[0],
            dq[1],
            e[0],
            e[1],
            tau[0],
            tau[1],
            tau_e[0],
            tau_e[1],
            f[0],
            f[1],
            w[0],
            w[1],
            out.s[0],
            out.s[1],
            c.peer_q[0],
            c.peer_q[1],
            c.peer_delay,
            float(c.mode),
            alpha,
        )
        return c.send(t, q, dq)
