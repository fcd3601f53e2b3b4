"""The remote station, sans-I/O: the remote arm and its law, on :class:`teleop.shared.core.station.Station`'s tick.

The law runs on e_r = q_l(t - T_l) - q_r, the arm under M q'' + C q' + g = tau_r - tau_e + w_r (eq. 1):
a pymunk world with the wall (:mod:`teleop.remote_station.world`, tau_e from real contact), the
Euler-Lagrange model (``physics = "model"``, no wall) or the model against a compiled penalty wall
(``"fast-wall"``).
"""

from __future__ import annotations

from teleop.shared.core.compiled_station import CompiledStation
from teleop.shared.core.scenario import Scenario
from teleop.shared.core.station import ModelPlant, Plant, Station
from teleop.shared.core.trace import REMOTE_SCHEMA, remote_schema
from teleop.shared.model.chain import JointVec
from teleop.shared.model.laws import LawOutput


def make_plant(scenario: Scenario) -> Plant:
    """The plant named by ``scenario.remote.physics``: ``"pymunk"`` (the world with the wall),
    ``"model"`` (the chain model, no wall) or ``"fast-wall"`` (the chain model against the same wall,
    compiled penalty contact: :mod:`teleop.shared.model.contact`)."""
    side = scenario.remote
    if scenario.remote.physics == "model":
        return ModelPlant(side.arm, side.q0, side.dq0)
    if scenario.remote.physics == "fast-wall":
        from teleop.shared.model.contact import WallPlant  # its ee_radius default is the world's (a test says so)

        return WallPlant(side.arm, side.q0, side.dq0, wall=scenario.wall)
    from teleop.remote_station.world import ArmWorld, WorldParams

    return ArmWorld(side.arm, side.q0, side.dq0, params=WorldParams(wall=scenario.wall))


class RemoteStation(Station):
    """Remote arm (pymunk world with the wall, or the model) + law."""

    side_name = "remote"
    schema = REMOTE_SCHEMA

    schema_for = staticmethod(remote_schema)

    def _make_plant(self) -> Plant:
        return make_plant(self.scenario)

    def _row(self, t: float, q: JointVec, dq: JointVec, e: JointVec, tau: JointVec, out: LawOutput, extra: JointVec,
             target: JointVec | None, w: JointVec, alpha: float) -> tuple[float, ...]:  # fmt: skip
        c, plant = self.coupling, self.plant
        f, tau_e = plant.contact_force, plant.tau_e
        return (t, *q, *dq, *e, *tau, *tau_e, *f, *w, *out.s, *c.peer_q, c.peer_delay, float(c.mode), alpha,
                *(0.0,) * (5 * self.dof))  # the passivity layer's columns: this reference runs without it  # fmt: skip


def compiled_station(scenario: Scenario, side: str, *, epoch: int, dt: float | None = None) -> CompiledStation:
    """The daemons' station of ``side``: :class:`CompiledStation`, with the pymunk world it steps
    between its compiled halves when the remote's physics is ``"pymunk"``."""
    plant = make_plant(scenario) if side == "remote" and scenario.remote.physics == "pymunk" else None
    return CompiledStation(scenario, side, epoch=epoch, dt=dt, plant=plant)


__all__ = ["REMOTE_SCHEMA", "RemoteStation", "compiled_station", "make_plant", "remote_schema"]
