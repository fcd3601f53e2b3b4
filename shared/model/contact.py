"""The compiled wall ("fast-wall"): the remote arm as the chain model with a penalty end-effector contact.

The pymunk world's geometry (:mod:`teleop.remote_station.world`): a circle of radius ``ee_radius``
at the tip of link n against a slab ``x >= wall_x``, ``y_min <= y <= y_max``, ``depth`` deep, with
Coulomb friction. The maths is :func:`teleop.shared.model.kernel.wall_step`; this module packs its
arrays and keeps the plant's Python face, as :class:`teleop.shared.core.station.ModelPlant` does.

Per substep of ``dt / substeps``: overlap ``d`` and outward normal ``n`` from the slab's nearest
point; a penalty written as the natural frequency ``omega`` and damping ratio ``zeta`` of the
contact mode (as MuJoCo's solref): ``F_n = max(0, m_n (omega^2 d - 2 zeta omega v_n))``, ``m_n = 1 /
(n^T J M^-1 J^T n)`` the effective mass along the normal at the current pose (so a 2 kg arm and a
50 g stylus get the same contact); tangentially a stick spring of the same frequency toward the
anchor set where the contact began, capped at ``mu F_n`` (beyond it the anchor slides: Coulomb
slip); then a semi-implicit Euler step under ``tau_cmd + J^T F``. ``contact_force`` and ``tau_e =
-J^T F`` are the means over the substeps, like the world's. No restitution (elasticity 0).

Defaults (:class:`ContactParams`, cross-validated against pymunk in ``tests/test_fast_wall.py``):
``omega = 1000`` rad/s gives a resting overlap ``F / (m_n omega^2)`` of 0.06 mm for the 2-DoF arm's
~30 N on ~0.5 kg and about the same for the 3-DoF stylus's ~2 N on a few grams, below pymunk's
0.2 mm ``collision_slop`` (the poses agree to ~1e-4 rad; a fixed stiffness cannot serve both:
2e5 N/m critically damped for 0.5 kg diverged on the stylus); ``damping_ratio = 1``, critical;
``substeps = 4`` (0.25 ms): ``omega h = 0.25``, far inside semi-implicit Euler's bound of 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from teleop.shared.config import check, field_spec
from teleop.shared.model import kernel
from teleop.shared.model.chain import ChainModel, JointVec

__all__ = ["ContactParams", "WallPlant"]

WALL_DEPTH = 10.0  # m, depth of the slab behind the face (the pymunk world's _WALL_DEPTH)


@dataclass(frozen=True, slots=True)
class ContactParams:
    """The penalty contact's settings (see the module docstring for why these defaults)."""

    omega: float = field_spec(1000.0, unit="rad/s", gt=0.0, help="natural frequency of the contact mode "
        "(stiffness m_eff omega^2)")  # fmt: skip
    damping_ratio: float = field_spec(1.0, ge=0.0, help="damping ratio of the contact mode (1: critical)")
    substeps: int = field_spec(4, ge=1, help="semi-implicit Euler substeps per plant step")
    ee_radius: float = field_spec(0.02, unit="m", gt=0.0, help="end-effector circle radius (the world's default)")

    def __post_init__(self) -> None:
        check(self)


class WallPlant:
    """The chain model integrated against a wall (or in free space when ``wall`` is None).

    Args:
        arm: the true arm (its Theta and friction drive the dynamics, its lengths the kinematics).
        q0, dq0: initial joint positions (rad) and velocities (rad/s), shape (n,).
        wall: the wall (anything with ``x``, ``friction``, ``y_min``, ``y_max``), or None.
        params: the contact settings.

    After each :meth:`step`: ``contact_force`` (N, world frame, the wall on the end effector),
    ``tau_e`` (N m, ``-J^T F``), ``in_contact``, ``penetration`` (m). A step whose result is
    not finite keeps the last good position, stops the arm and sets ``diverged``.
    """

    def __init__(self, arm: ChainModel, q0: JointVec, dq0: JointVec, *, wall: object | None,
                 params: ContactParams | None = None) -> None:  # fmt: skip
        n = arm.n
        if len(q0) != n or len(dq0) != n:
            raise ValueError(f"WallPlant: q0 and dq0 must have {n} entries, got {len(q0)} and {len(dq0)}")
        params = ContactParams() if params is None else params
        self.arm = arm
        self.n = n
        self.params = params
        self._plant = kernel.pack_plant(arm)
        self._wall = kernel.pack_wall(
            arm.length,
            x=float(getattr(wall, "x", 0.0)),
            y_min=float(getattr(wall, "y_min", -1.0)),
            y_max=float(getattr(wall, "y_max", 1.0)),
            depth=WALL_DEPTH,
            radius=params.ee_radius,
            mu=float(getattr(wall, "friction", 0.0)),
            omega=params.omega,
            zeta=params.damping_ratio,
            substeps=params.substeps,
            enabled=wall is not None,
        )
        self._x = np.zeros(6 * n)
        self._x[: 2 * n] = (*q0, *dq0)
        self._tau = np.zeros(n)
        self._c = np.zeros(kernel.C_HEAD + n)
        self.q: JointVec = tuple(self._x[:n].tolist())
        self.dq: JointVec = tuple(self._x[n : 2 * n].tolist())
        self.contact_force: tuple[float, float] = (0.0, 0.0)
        self.tau_e: JointVec = (0.0,) * n
        self.in_contact = False
        self.penetration = 0.0
        self.diverged = False

    def step(self, tau: JointVec, dt: float) -> None:
        """Advance by dt (s) under joint torque ``tau`` (N m, (n,)), the contact force added inside."""
        n, x, c = self.n, self._x, self._c
        self._tau[:] = tau
        kernel.wall_step(self._plant, self._wall, x, self._tau, dt, c)
        v = x[: 2 * n].tolist()
        cv = c.tolist()
        if not all(map(math.isfinite, v)) or not all(map(math.isfinite, cv[: kernel.C_HEAD])):
            self.diverged = True  # keep the last good position, stop the arm, forget the contact
            x[:n] = self.q
            x[n : 2 * n] = 0.0
            c[:] = 0.0
            self.dq = (0.0,) * n
            self.contact_force, self.tau_e = (0.0, 0.0), (0.0,) * n
            self.in_contact, self.penetration = False, 0.0
            return
        self.diverged = False
        self.q, self.dq = tuple(v[:n]), tuple(v[n:])
        self.contact_force = (cv[kernel.C_FX], cv[kernel.C_FY])
        self.tau_e = tuple(cv[kernel.C_HEAD :])
        self.in_contact = cv[kernel.C_IN_CONTACT] != 0.0
        self.penetration = cv[kernel.C_PEN]
