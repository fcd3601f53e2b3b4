"""The local (master) station as a sans-I/O object: simulated haptic arm, operator, law.

``LocalStation.step(t, inbox) -> outbox`` advances the master arm one tick: it books
the remote states that arrived, runs the control law on the coordination error
e_l = q_r(t - T_r) - q_l, adds the simulated operator's torque and the disturbance, and
integrates the Euler-Lagrange model (eq. 1: M q'' + C q' + g = tau_l + tau_h + w_l).
No clock, no sockets: the daemon and the offline simulator drive it the same way. The tick
itself is :class:`shared.station.Station`'s.
"""

from __future__ import annotations

import math

from shared.arm import Vec2
from shared.control import LawOutput, saturate
from shared.coupling import CouplingParams
from shared.scenario import OperatorParams
from shared.station import MAX_CATCH_UP, Station, blend, coupled_torque, finite2
from shared.trace import Schema

__all__ = ["LOCAL_SCHEMA", "MAX_CATCH_UP", "LocalStation", "blend", "coupled_torque", "finite2", "operator_torque"]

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
    k, b = op.stiffness, op.damping
    tau = (
        k * (target[0] - q[0]) - b * dq[0] + op.alpha[0] - op.k_h * s[0],
        k * (target[1] - q[1]) - b * dq[1] + op.alpha[1] - op.k_h * s[1],
    )
    return saturate(tau, op.torque_limit), target


class LocalStation(Station):
    """Master arm (Euler-Lagrange model) + simulated operator + control law."""

    side_name = "local"
    schema = LOCAL_SCHEMA

    @property
    def params(self) -> CouplingParams:
        return self.coupling.params

    def _extra(self, t: float, q: Vec2, dq: Vec2, s: Vec2) -> tuple[Vec2, Vec2 | None]:
        """The operator's torque tau_h on the master."""
        return operator_torque(self.scenario.operator, t, q, dq, s)

    def _row(self, t: float, q: Vec2, dq: Vec2, e: Vec2, tau: Vec2, out: LawOutput, extra: Vec2,
             target: Vec2 | None, w: Vec2, alpha: float) -> tuple[float, ...]:  # fmt: skip
        c = self.coupling
        setpoint = target if target is not None else (math.nan, math.nan)
        return (
            t, q[0], q[1], dq[0], dq[1], e[0], e[1], tau[0], tau[1], extra[0], extra[1], w[0], w[1],
            out.s[0], out.s[1], c.peer_q[0], c.peer_q[1], c.peer_delay, float(c.mode), alpha,
            setpoint[0], setpoint[1],
        )  # fmt: skip
