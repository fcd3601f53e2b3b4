"""The compiled wall ("fast-wall"): the remote arm as the chain model with a penalty end-effector contact.

The same geometry as the pymunk world (:mod:`teleop.remote_station.world`): a circle of radius
``ee_radius`` at the tip of link n against a slab ``x >= wall_x`` for ``y_min <= y <= y_max``,
``depth`` deep, with Coulomb friction ``friction``. The maths is :func:`teleop.shared.model.kernel.wall_step`
(compiled with the rest of the kernel: numba's cache is per file); this module packs its arrays and
keeps the plant's Python face (``q``, ``dq``, ``contact_force``, ``tau_e``, ``step``), as
:class:`teleop.shared.core.station.ModelPlant` does for free space.

Contact model, per substep of ``dt / substeps``: overlap ``d`` and outward normal ``n`` from the
nearest point of the slab; normal force ``max(0, k d - c v_n)``; tangential force from a stick
spring ``k_t`` (damping ``c_t``) anchored where the contact began, capped at ``mu F_n`` (the anchor
slides beyond the cap: Coulomb slip); ``tau = tau_cmd + J^T F``, then one semi-implicit Euler step
of the chain (velocity first, as the model plant). ``contact_force`` and ``tau_e = -J^T F`` are
the means over the step's substeps, like the world's (the impulse over the step / dt).

Defaults (:class:`ContactParams`), chosen with ``tests/test_fast_wall.py`` (cross-validation on
the paper scenarios against pymunk):

* ``stiffness = 2e5`` N/m: 0.1-0.2 mm of overlap at the paper scenarios' 15-35 N, the same order as
  pymunk's resting overlap (its ``collision_slop``, 0.2 mm), so the contact pose is the same to
  ~1e-4 rad; the normal mode (end-effector effective mass ~0.3-1 kg) is ~450-800 rad/s, 0.1-0.2 rad
  per 0.25 ms substep, well inside semi-implicit Euler's bound of 2.
* ``damping = 600`` N s/m: about critical for 0.5 kg (2 sqrt(k m) = 630), so an impact does not
  bounce (the world's wall has elasticity 0 in every scenario) and c h / m ~ 0.3 per substep.
* ``tangential_stiffness = 2e5`` N/m, ``tangential_damping = 600`` N s/m: sticking creeps by
  F_t / k_t < 0.1 mm, as pymunk's friction constraint holds the point to its slop.
* ``substeps = 4`` (0.25 ms): the kernel step costs ~1 us each, so four stay far under pymunk's 2.

Elasticity (restitution) is not modelled: the penalty damping stands for elasticity 0.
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

    stiffness: float = field_spec(2e5, unit="N/m", gt=0.0, help="normal penalty stiffness")
    damping: float = field_spec(600.0, unit="N s/m", ge=0.0, help="normal penalty damping (on approach speed)")
    tangential_stiffness: float = field_spec(2e5, unit="N/m", gt=0.0, help="stick spring from the contact anchor")
    tangential_damping: float = field_spec(600.0, unit="N s/m", ge=0.0, help="damping of tangential speed")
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
            stiffness=params.stiffness,
            damping=params.damping,
            tangential_stiffness=params.tangential_stiffness,
            tangential_damping=params.tangential_damping,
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
