"""The local (master) station, sans-I/O: the master arm (Euler-Lagrange model), the operator, the law.

On :class:`teleop.shared.core.station.Station`'s tick: the law on e_l = q_r(t - T_r) - q_l plus the
operator's torque tau_h and the disturbance, under M q'' + C q' + g = tau_l + tau_h + w_l (eq. 1).
The operator is the scenario's script, or an :class:`~teleop.shared.core.operator_input.ExternalOperator`
(:meth:`LocalStation.use_external_operator`) fed through ``step``'s ``operator_inbox``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from teleop.shared.core.operator_input import ExternalOperator
from teleop.shared.core.scenario import OperatorParams
from teleop.shared.core.station import Station, StepResult
from teleop.shared.core.trace import LOCAL_SCHEMA, local_schema
from teleop.shared.model.chain import JointVec
from teleop.shared.model.laws import LawOutput, saturate
from teleop.shared.protocol.wire import StateMsg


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

    schema_for = staticmethod(local_schema)

    operator_input: ExternalOperator | None = None

    def use_external_operator(self, operator: ExternalOperator) -> None:
        """Take the operator's set-points from ``operator`` instead of the scenario's script
        (its spring, damping and torque limit stay the scenario's ``[operator]``)."""
        self.operator_input = operator

    def step(self, t: float, inbox: Sequence[bytes | StateMsg], *, peer_alive: bool = True, rearm: bool = False,
             operator_inbox: Sequence[tuple[float, JointVec]] = ()) -> StepResult:  # fmt: skip
        """:meth:`teleop.shared.core.station.Station.step`, with the operator's ready set-points that
        arrived (``(t_arrival, q)``, station time s, rad) booked first when the operator is external."""
        if operator_inbox and self.operator_input is not None:
            self.operator_input.receive(operator_inbox)
        return super().step(t, inbox, peer_alive=peer_alive, rearm=rearm)

    def _extra(self, t: float, q: JointVec, dq: JointVec, s: JointVec) -> tuple[JointVec, JointVec | None]:
        """The operator's torque tau_h on the master (N m) and its set-point (rad; None: released, no torque)."""
        op, external = self.scenario.operator, self.operator_input
        target = op.script(t) if external is None else external.target(t)
        if target is None:
            return self._zero, None
        return spring_torque(op, target, q, dq, s), target

    def _row(self, t: float, q: JointVec, dq: JointVec, e: JointVec, tau: JointVec, out: LawOutput, extra: JointVec,
             target: JointVec | None, w: JointVec, alpha: float) -> tuple[float, ...]:  # fmt: skip
        c = self.coupling
        setpoint = target if target is not None else (math.nan,) * self.dof
        return (t, *q, *dq, *e, *tau, *extra, *w, *out.s, *c.peer_q, c.peer_delay, float(c.mode), alpha, *setpoint,
                *(0.0,) * (5 * self.dof))  # the passivity layer's columns: this reference runs without it  # fmt: skip


__all__ = ["LOCAL_SCHEMA", "LocalStation", "local_schema", "spring_torque"]
