"""The local (master) station as a sans-I/O object: simulated haptic arm, operator, law.

``LocalStation.step(t, inbox) -> outbox`` advances the master arm one tick: it books
the remote states that arrived, runs the control law on the coordination error
e_l = q_r(t - T_r) - q_l, adds the simulated operator's torque and the disturbance, and
integrates the Euler-Lagrange model (eq. 1: M q'' + C q' + g = tau_l + tau_h + w_l).
No clock, no sockets: the daemon and the offline simulator drive it the same way. The tick
itself is :class:`teleop.shared.core.station.Station`'s.

The operator is the scenario's scripted model by default; :meth:`LocalStation.use_external_operator`
puts an :class:`~teleop.shared.core.operator_input.ExternalOperator` in its place, whose set-points come
in as an input of :meth:`LocalStation.step` (``operator_inbox``), not from a socket.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from teleop.shared.core.coupling import CouplingParams
from teleop.shared.core.operator_input import ExternalOperator
from teleop.shared.core.scenario import OperatorParams
from teleop.shared.core.station import MAX_CATCH_UP, Station, StepResult, blend, coupled_torque, finite2
from teleop.shared.core.trace import Schema
from teleop.shared.model.arm import Vec2
from teleop.shared.model.laws import LawOutput, saturate
from teleop.shared.protocol.wire import StateMsg

__all__ = [
    "LOCAL_SCHEMA",
    "MAX_CATCH_UP",
    "LocalStation",
    "blend",
    "coupled_torque",
    "finite2",
    "operator_torque",
    "spring_torque",
]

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


def operator_torque(op: OperatorParams, t: float, q: Vec2, dq: Vec2, s: Vec2) -> tuple[Vec2, Vec2 | None]:
    """The simulated human's torque tau_h (N m) and the set-point in force (rad, or None).

    tau_h = sat(K (q_set - q) - B q' + alpha_h - k_h s_l): a spring-damper toward the
    scripted set-point (passive), with the non-passive terms of eq. 3 when configured.
    """
    target = op.script(t)
    if target is None:
        return (0.0, 0.0), None
    return spring_torque(op, target, q, dq, s), target


def spring_torque(op: OperatorParams, target: Vec2, q: Vec2, dq: Vec2, s: Vec2) -> Vec2:
    """The operator's spring-damper toward ``target`` (rad): sat(K (target - q) - B q' + alpha_h - k_h s_l) (N m)."""
    k, b = op.stiffness, op.damping
    tau = (
        k * (target[0] - q[0]) - b * dq[0] + op.alpha[0] - op.k_h * s[0],
        k * (target[1] - q[1]) - b * dq[1] + op.alpha[1] - op.k_h * s[1],
    )
    return saturate(tau, op.torque_limit)


class LocalStation(Station):
    """Master arm (Euler-Lagrange model) + simulated operator + control law."""

    side_name = "local"
    schema = LOCAL_SCHEMA
    operator_input: ExternalOperator | None = None

    @property
    def params(self) -> CouplingParams:
        return self.coupling.params

    def use_external_operator(self, operator: ExternalOperator) -> None:
        """Take the operator's set-points from ``operator`` instead of the scenario's script
        (its spring, damping and torque limit stay the scenario's ``[operator]``)."""
        self.operator_input = operator

    def step(self, t: float, inbox: Sequence[bytes | StateMsg], *, peer_alive: bool = True, rearm: bool = False,
             operator_inbox: Sequence[tuple[float, bytes]] = ()) -> StepResult:  # fmt: skip
        """:meth:`teleop.shared.core.station.Station.step`, with the operator's set-points that arrived
        (``(t_arrival, payload)``, station time) booked first when the operator is external."""
        if operator_inbox and self.operator_input is not None:
            self.operator_input.receive(operator_inbox, self.plant.q)
        return super().step(t, inbox, peer_alive=peer_alive, rearm=rearm)

    def _extra(self, t: float, q: Vec2, dq: Vec2, s: Vec2) -> tuple[Vec2, Vec2 | None]:
        """The operator's torque tau_h on the master."""
        external = self.operator_input
        if external is None:
            return operator_torque(self.scenario.operator, t, q, dq, s)
        target = external.target(t)
        if target is None:  # released: a hand off the handle
            return (0.0, 0.0), None
        return spring_torque(self.scenario.operator, target, q, dq, s), target

    def _row(self, t: float, q: Vec2, dq: Vec2, e: Vec2, tau: Vec2, out: LawOutput, extra: Vec2,
             target: Vec2 | None, w: Vec2, alpha: float) -> tuple[float, ...]:  # fmt: skip
        c = self.coupling
        setpoint = target if target is not None else (math.nan, math.nan)
        return (
            t, q[0], q[1], dq[0], dq[1], e[0], e[1], tau[0], tau[1], extra[0], extra[1], w[0], w[1],
            out.s[0], out.s[1], c.peer_q[0], c.peer_q[1], c.peer_delay, float(c.mode), alpha,
            setpoint[0], setpoint[1],
        )  # fmt: skip
