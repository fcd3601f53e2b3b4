"""The local (master) station as a sans-I/O object: simulated haptic arm, operator, law.

``LocalStation.step(t, inbox) -> outbox`` advances the master arm one tick: it books
the remote states that arrived, runs the control law on the coordination error
e_l = q_r(t - T_r) - q_l, adds the simulated operator's torque and the disturbance, and
integrates the Euler-Lagrange model (eq. 1: M q'' + C q' + g = tau_l + tau_h + w_l).
No clock, no sockets: the daemon and the offline simulator drive it the same way.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from shared.arm import Vec2, integrate
from shared.control import Law, LawOutput, hold_torque, saturate
from shared.coupling import CouplingParams, PeerCoupling, coupling_from_scenario
from shared.scenario import OperatorParams, Scenario, SideParams
from shared.trace import Schema
from shared.wire import StateMsg

LOCAL_SCHEMA: Schema = (
    ("t", 1),
    ("q_l", 2),
    ("dq_l", 2),
    ("e_l", 2),
    ("tau_l", 2),
    ("tau_h", 2),
    ("w_l", 2),
    ("s_l", 2),
    ("q_r_seen", 2),
    ("delay_l", 1),
    ("mode_l", 1),
    ("alpha_l", 1),
    ("setpoint", 2),
)
MAX_CATCH_UP = 200  # plant steps per call when ticks were missed (0.2 s at 1 kHz)


def operator_torque(op: OperatorParams, t: float, q: Vec2, dq: Vec2, s: Vec2) -> tuple[Vec2, Vec2 | None]:
    """The simulated human's torque tau_h (N m) and the set-point in force (rad, or None).

    tau_h = sat(K (q_set - q) - B q' + alpha_h - k_h s_l): a spring-damper toward the
    scripted set-point (passive), with the non-passive terms of eq. 3 when configured.
    """
    target = op.script(t)
    if target is None:
        return (0.0, 0.0), None
    k, b = op.stiffness, op.damping
    tau = (
        k * (target[0] - q[0]) - b * dq[0] + op.alpha[0] - op.k_h * s[0],
        k * (target[1] - q[1]) - b * dq[1] + op.alpha[1] - op.k_h * s[1],
    )
    return saturate(tau, op.torque_limit), target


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
    e: Vec2 = (0.0, 0.0)
    if alpha > 0.0:
        e = (c.peer_q[0] - q[0], c.peer_q[1] - q[1])
        de = (c.peer_dq[0] - dq[0], c.peer_dq[1] - dq[1])
        if finite2(e) and finite2(de) and finite2(w0):
            hold = (0.0, 0.0) if alpha >= 1.0 else hold_torque(side.theta0, q, dq, damping=c.params.hold_damping, gravity=side.arm.gravity)
            out = law.step(q, dq, e, de, w0)
            tau = saturate(blend(alpha, out.tau, hold), side.torque_limit)
            if finite2(tau):
                return tau, out, e, alpha
        c.fault()  # never feed a non-finite value on: hold
        e = (0.0, 0.0)
    hold = hold_torque(side.theta0, q, dq, damping=c.params.hold_damping, gravity=side.arm.gravity)
    if not finite2(hold):  # the own state itself is not finite
        if alpha <= 0.0:
            c.fault()
        hold = (0.0, 0.0)
    return saturate(hold, side.torque_limit), LawOutput(hold, dq, False), e, 0.0


class LocalStation:
    """Master arm + simulated operator + control law, advanced by :meth:`step`.

    Args:
        scenario: the parsed scenario (arms, law, operator, disturbance, channel).
        coupling: the shared receive/egress/state-machine object (egress = local_to_remote).
        dt: plant integration step (s), the tick period.
    """

    schema = LOCAL_SCHEMA

    def __init__(self, scenario: Scenario, coupling: PeerCoupling, *, dt: float) -> None:
        self.scenario = scenario
        self.side = scenario.local
        self.law = scenario.make_law("local")
        self.coupling = coupling
        self.dt = dt
        self.q: Vec2 = self.side.q0
        self.dq: Vec2 = self.side.dq0
        self.t_last: float | None = None
        self.row: tuple[float, ...] = ()

    @classmethod
    def from_scenario(cls, scenario: Scenario, *, epoch: int, dt: float | None = None) -> LocalStation:
        """The station of a scenario, its egress line seeded from the scenario seed."""
        step = scenario.dt if dt is None else dt
        return cls(scenario, coupling_from_scenario(scenario, "local", epoch=epoch, dt=step), dt=step)

    @property
    def params(self) -> CouplingParams:
        return self.coupling.params

    def _forces(self, t: float, q: Vec2, dq: Vec2, alpha: float) -> tuple[Vec2, LawOutput, Vec2, float, Vec2, Vec2 | None, Vec2]:
        """The torques of one step at time t: ``(tau, law output, e, alpha, tau_h, set-point, w)``."""
        c, sc = self.coupling, self.scenario
        tau, out, e, alpha = coupled_torque(c, self.law, self.side, q, dq, alpha, sc.disturbance.nominal("local", t))
        tau_h, target = operator_torque(sc.operator, t, q, dq, out.s)
        w = sc.disturbance.on("local", t)
        if not (finite2(tau_h) and finite2(w)):  # operator model or disturbance: count, leave it out
            c.fault()
            tau_h = tau_h if finite2(tau_h) else (0.0, 0.0)
            w = w if finite2(w) else (0.0, 0.0)
        return tau, out, e, alpha, tau_h, target, w

    def _catch_up(self, t_last: float, n: int, *, stalled: bool) -> None:
        """Integrate the ``n`` plant steps of missed ticks, before this tick samples the arm.

        The arm's own servo loop is taken to have kept running: each missed tick's torque is
        evaluated at its own time and state, with the coupling frozen as it was (same blend
        weight, the last peer sample), as a station whose controller runs on its own real-time
        hardware would do while the network side is late. (Holding one torque over a gap of
        tens of milliseconds makes the stiff finite-time laws diverge.) After a gap longer than
        ``link_timeout`` (this station stalled) the missed steps use the safe hold instead.
        """
        side, q, dq = self.side, self.q, self.dq
        alpha = 0.0 if stalled else self.coupling.alpha
        for j in range(1, n + 1):
            tau, _, _, alpha, tau_h, _, w = self._forces(t_last + j * self.dt, q, dq, alpha)
            q, dq = integrate(side.arm, q, dq, (tau[0] + tau_h[0] + w[0], tau[1] + tau_h[1] + w[1]), self.dt)
        if finite2(q) and finite2(dq):
            self.q, self.dq = q, dq
        else:
            self.coupling.fault()
            self.dq = (0.0, 0.0)

    def step(self, t: float, inbox: Iterable[bytes | StateMsg]) -> list[StateMsg]:
        """One tick at time t (s): returns the states to publish now.

        After missed ticks (``t`` more than one period after the last call) the arm is first
        brought to time ``t`` (:meth:`_catch_up`, at most ``MAX_CATCH_UP`` steps in all), so the
        state sampled, traced and sent at ``t`` is the arm's state at ``t``.
        """
        c = self.coupling
        c.receive(t, inbox)
        side = self.side
        steps = 1 if self.t_last is None else max(1, min(MAX_CATCH_UP, round((t - self.t_last) / self.dt)))
        if steps > 1:  # missed ticks: bring the arm to time t first, so what we sample and send is q(t)
            t_last = self.t_last
            assert t_last is not None
            self._catch_up(t - steps * self.dt, steps - 1, stalled=t - t_last > c.params.link_timeout)
        self.t_last = t
        q, dq = self.q, self.dq
        alpha = c.update(t, q, dq)
        tau, out, e, alpha, tau_h, target, w = self._forces(t, q, dq, alpha)
        total = (tau[0] + tau_h[0] + w[0], tau[1] + tau_h[1] + w[1])
        qn, dqn = integrate(side.arm, q, dq, total, self.dt)
        if finite2(qn) and finite2(dqn):
            self.q, self.dq = qn, dqn
        else:  # the model blew up: keep the last good state, hold
            c.fault()
            self.dq = (0.0, 0.0)
        setpoint = target if target is not None else (math.nan, math.nan)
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
            tau_h[0],
            tau_h[1],
            w[0],
            w[1],
            out.s[0],
            out.s[1],
            c.peer_q[0],
            c.peer_q[1],
            c.peer_delay,
            float(c.mode),
            alpha,
            setpoint[0],
            setpoint[1],
        )
        return c.send(t, q, dq)
