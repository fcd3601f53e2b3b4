"""The remote station as a sans-I/O object: remote arm (pymunk world or model) and its law.

``RemoteStation.step(t, inbox) -> outbox`` books the local states that arrived, runs the
law on e_r = q_l(t - T_l) - q_r, and advances the remote arm under
M q'' + C q' + g = tau_r - tau_e + w_r (eq. 1). By default the arm lives in a pymunk
world with a wall (:mod:`teleop.remote_station.world`), where tau_e comes from real contact;
``remote_physics = "model"`` integrates the Euler-Lagrange model instead (no wall).
The tick itself is :class:`teleop.shared.core.station.Station`'s.
"""

from __future__ import annotations

from teleop.shared.core.scenario import Scenario
from teleop.shared.core.station import ModelPlant, Plant, Station
from teleop.shared.core.trace import Schema
from teleop.shared.model.arm import Vec2
from teleop.shared.model.laws import LawOutput

__all__ = ["REMOTE_SCHEMA", "ModelPlant", "RemoteStation", "make_plant"]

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


def make_plant(scenario: Scenario) -> Plant:
    """The plant named by ``scenario.remote_physics`` (``"pymunk"`` or ``"model"``)."""
    side = scenario.remote
    if scenario.remote_physics == "model":
        return ModelPlant(side.arm, side.q0, side.dq0)
    from teleop.remote_station.world import ArmWorld, WorldParams

    return ArmWorld(side.arm, side.q0, side.dq0, params=WorldParams(wall=scenario.wall))


class RemoteStation(Station):
    """Remote arm (pymunk world with the wall, or the model) + law."""

    side_name = "remote"
    schema = REMOTE_SCHEMA

    def _make_plant(self) -> Plant:
        return make_plant(self.scenario)

    def _row(self, t: float, q: Vec2, dq: Vec2, e: Vec2, tau: Vec2, out: LawOutput, extra: Vec2,
             target: Vec2 | None, w: Vec2, alpha: float) -> tuple[float, ...]:  # fmt: skip
        c, plant = self.coupling, self.plant
        f, tau_e = plant.contact_force, plant.tau_e
        return (
            t, q[0], q[1], dq[0], dq[1], e[0], e[1], tau[0], tau[1], tau_e[0], tau_e[1], f[0], f[1],
            w[0], w[1], out.s[0], out.s[1], c.peer_q[0], c.peer_q[1], c.peer_delay, float(c.mode), alpha,
        )  # fmt: skip
