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
from teleop.shared.core.station import Station, StepResult
from teleop.shared.core.trace import Schema
from teleop.shared.model.chain import JointVec
from teleop.shared.model.laws import LawOutput, saturate
from teleop.shared.protocol.wire import StateMsg


def local_schema(n: int) -> Schema:
    """The local trace row for an arm of n joints: joint-vector columns are n wide (names fixed)."""
    return (
        ("t", 1),
        ("q_l", n),
        ("dq_l", n),
        ("e_l", n),
        ("tau_l", n),
        ("tau_h", n),
        ("w_l", n),
        ("s_l", n),
        ("q_r_seen", n),
        ("delay_l", 1),
        ("mode_l", 1),
        ("alpha_l", 1),
        ("setpoint", n),
    )


LOCAL_SCHEMA: Schema = local_schema(2)
"""The local schema of the paper's 2-DoF arms (:func:`local_schema` for others)."""


def operator_torque(
    op: OperatorParams, t: float, q: JointVec, dq: JointVec, s: JointVec
) -> tuple[JointVec, JointVec | None]:
    """The simulated human's torque tau_h (N m) and the set-point in force (rad, or None).

    tau_h = sat(K (q_set - q) - B q' + alpha_h - k_h s_l): a spring-damper toward the
    scripted set-point (passive), with the non-passive terms of eq. 3 when configured.
    """
    target = op.script(t)
    if target is None:
        return (0.0,) * len(q), None
    return spring_torque(op, target, q, dq, s), target


def spring_torque(op: OperatorParams, target: JointVec, q: JointVec, dq: JointVec, s: JointVec) -> JointVec:
    """The operator's spring-damper toward ``target`` (rad): sat(K (target - q) - B q' + alpha_h - k_h s_l) (N m)."""
    k, b, k_h = op.stiffness, op.damping, op.k_h
    tau = tuple([
        k * (x - qi) - b * v + a - k_h * si for x, qi, v, a, si in zip(target, q, dq, op.alpha, s, strict=True)
    ])  # fmt: skip
    return saturate(tau, op.torque_limit)


class LocalStation(Station):
    """Master arm (Euler-Lagrange model) + simulated operator + control law."""

    side_name = "local"
    schema = LOCAL_SCHEMA

    @classmethod
    def schema_for(cls, dof: int) -> Schema:
        return local_schema(dof)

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

    def _extra(self, t: float, q: JointVec, dq: JointVec, s: JointVec) -> tuple[JointVec, JointVec | None]:
        """The operator's torque tau_h on the master."""
        external = self.operator_input
        if external is None:
            return operator_torque(self.scenario.operator, t, q, dq, s)
        target = external.target(t)
        if target is None:  # released: a hand off the handle
            return self._zero, None
        return spring_torque(self.scenario.operator, target, q, dq, s), target

    def _row(self, t: float, q: JointVec, dq: JointVec, e: JointVec, tau: JointVec, out: LawOutput, extra: JointVec,
             target: JointVec | None, w: JointVec, alpha: float) -> tuple[float, ...]:  # fmt: skip
        c = self.coupling
        setpoint = target if target is not None else (math.nan,) * self.dof
        return (t, *q, *dq, *e, *tau, *extra, *w, *out.s, *c.peer_q, c.peer_delay, float(c.mode), alpha, *setpoint)
