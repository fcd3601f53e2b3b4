"""The remote arm as a pymunk rigid-body world, with a wall for its end effector to meet.

The n-link chain of :mod:`teleop.shared.model.chain` (its conventions; body angles
``phi_i = q_1 + ... + q_i``, never wrapped) as n pymunk bodies and pivot joints (:func:`build_chain`),
under ``M q'' + C q' + g = tau_r - tau_e``, ``tau_e = -J(q)^T F``, F the wall's force on the end
effector (a circle of ``ee_radius`` on the tip, the only collision shape). The wall is a static slab
``_WALL_DEPTH`` deep behind ``x = wall.x``. Solver defaults: docs/FACTS.md (pymunk). Deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from operator import sub
from typing import Any

import pymunk
from teleop.shared.config import check, field_spec
from teleop.shared.core.scenario import WallParams
from teleop.shared.model.arm import Vec2
from teleop.shared.model.chain import ChainModel, JointVec

_EE_COLLISION_TYPE = 1
_WALL_COLLISION_TYPE = 2
_ARM_GROUP = 1  # shape filter group of the arm's shapes: they never collide with each other
_WALL_DEPTH = 10.0  # m, depth of the solid slab behind the wall face (far beyond any reach)


@dataclass(frozen=True, slots=True)
class WorldParams:
    """Settings of the pymunk world (docs/FACTS.md, pymunk, says why these defaults)."""

    substeps: int = field_spec(2, ge=1, help="pymunk steps per ArmWorld.step")
    ee_radius: float = field_spec(0.02, unit="m", gt=0.0, help="radius of the end-effector collision circle")
    wall: WallParams | None = field_spec(None, help="the wall, or None for free space")
    iterations: int = field_spec(10, ge=1, help="pymunk solver iterations per substep")
    collision_slop: float = field_spec(2e-4, unit="m", ge=0.0, help="contact overlap tolerated without correction")
    collision_error_rate: float = field_spec(50.0, unit="1/s", gt=0.0, help="rate at which larger overlap is "
        "removed; pymunk collision_bias = exp(-rate)")  # fmt: skip
    joint_error_rate: float = field_spec(500.0, unit="1/s", gt=0.0, help="rate at which pivot-joint error is "
        "removed; pymunk error_bias = exp(-rate) on both joints")  # fmt: skip
    joint_max_bias: float = field_spec(math.inf, unit="m/s", gt=0.0, allow_inf=True, help="largest joint "
        "error-correction speed (may be inf)")  # fmt: skip

    def __post_init__(self) -> None:
        check(self)


def build_chain(
    space: pymunk.Space, arm: ChainModel, q0: JointVec, dq0: JointVec, *, joint_error_rate: float,
    joint_max_bias: float = math.inf,
) -> tuple[list[pymunk.Body], list[pymunk.PivotJoint]]:  # fmt: skip
    """Add the n links of ``arm`` at (q0, dq0) to ``space``: n bodies (mass m_i, moment I_i about the
    centre at lc_i; angle phi_i = q_1 + ... + q_i), n pivot joints (the first to the static base, error
    removed at ``joint_error_rate``, 1/s), no shapes. Returns (bodies, joints), base to tip."""
    bodies: list[pymunk.Body] = []
    joints: list[pymunk.PivotJoint] = []
    parent, parent_anchor = space.static_body, (0.0, 0.0)
    jx = jy = 0.0  # position of joint i (m)
    jvx = jvy = 0.0  # its velocity (m/s)
    phi = w = 0.0
    for i in range(arm.n):
        phi += float(q0[i])
        w += float(dq0[i])
        c, s = math.cos(phi), math.sin(phi)
        lc, length = arm.com[i], arm.length[i]
        body = pymunk.Body(arm.mass[i], arm.inertia[i])
        body.position = (jx + lc * c, jy + lc * s)
        body.angle = phi
        body.velocity = (jvx - w * lc * s, jvy + w * lc * c)
        body.angular_velocity = w
        pivot = pymunk.PivotJoint(parent, body, parent_anchor, (-lc, 0.0))
        pivot.error_bias = math.exp(-joint_error_rate)
        pivot.max_bias = joint_max_bias
        pivot.collide_bodies = False
        space.add(body, pivot)
        bodies.append(body)
        joints.append(pivot)
        jx, jy = jx + length * c, jy + length * s
        jvx, jvy = jvx - w * length * s, jvy + w * length * c
        parent, parent_anchor = body, (length - lc, 0.0)
    return bodies, joints


class ArmWorld:
    """A pymunk world holding the n-link arm at (q0 rad, dq0 rad/s; zero when omitted), shape (n,),
    and (optionally) the wall. Masses and moments go to pymunk as they are; joint friction is not
    simulated. After each :meth:`step`: :attr:`contact_force` (N, world frame, averaged over the
    step) and :attr:`in_contact` (a contact in any substep).
    """

    __slots__ = (
        "arm",
        "params",
        "space",
        "links",
        "time",
        "n",
        "_imp_x",
        "_imp_y",
        "_touched",
        "_force",
        "_in_contact",
        "_substeps",
        "_state",
    )

    def __init__(
        self, arm: ChainModel, q0: JointVec, dq0: JointVec | None = None, *, params: WorldParams | None = None
    ) -> None:
        params = params if params is not None else WorldParams()
        n = arm.n
        dq0 = dq0 if dq0 is not None else (0.0,) * n
        for name, vec in (("q0", q0), ("dq0", dq0)):
            if len(vec) != n or not all(math.isfinite(v) for v in vec):
                raise ValueError(f"ArmWorld: {name} must be {n} finite numbers (one per link), got {vec!r}")
        self.arm = arm
        self.n = n
        self.params = params
        self.time = 0.0  # s, simulated time since construction

        space = pymunk.Space()
        space.gravity = (0.0, -arm.gravity)
        space.iterations = params.iterations
        space.collision_slop = params.collision_slop
        space.collision_bias = math.exp(-params.collision_error_rate)
        self.space = space

        bodies, _ = build_chain(
            space, arm, q0, dq0, joint_error_rate=params.joint_error_rate, joint_max_bias=params.joint_max_bias
        )
        self.links = tuple(bodies)
        self._state: tuple[JointVec, JointVec] | None = None  # (q, dq) of the current pose, read on demand

        tip_link = bodies[-1]
        tip = arm.length[-1] - arm.com[-1]  # end effector along link n from its centre of mass (m)
        ee = pymunk.Circle(tip_link, params.ee_radius, (tip, 0.0))
        ee.friction = 1.0  # pymunk multiplies coefficients: the wall's values are effective
        ee.elasticity = 1.0
        ee.collision_type = _EE_COLLISION_TYPE
        ee.filter = pymunk.ShapeFilter(group=_ARM_GROUP)
        space.add(ee)

        wall = params.wall
        if wall is not None:
            x0, x1 = wall.x, wall.x + _WALL_DEPTH
            box = [(x0, wall.y_min), (x1, wall.y_min), (x1, wall.y_max), (x0, wall.y_max)]
            shape = pymunk.Poly(space.static_body, box)
            shape.friction = wall.friction
            shape.elasticity = wall.elasticity
            shape.collision_type = _WALL_COLLISION_TYPE
            space.add(shape)
            space.on_collision(_EE_COLLISION_TYPE, _WALL_COLLISION_TYPE, post_solve=self._on_post_solve)

        self._substeps = params.substeps
        self._imp_x = 0.0
        self._imp_y = 0.0
        self._touched = False
        self._force: Vec2 = (0.0, 0.0)
        self._in_contact = False

    # -- simulation -----------------------------------------------------------------------

    def _on_post_solve(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        # The handler orders the shapes (end effector, wall); total_impulse is then the impulse
        # applied to the first shape's body: the wall's push on the end effector (world frame).
        impulse = arbiter.total_impulse
        self._imp_x += impulse.x
        self._imp_y += impulse.y
        self._touched = True

    def step(self, tau: JointVec, dt: float) -> None:
        """Advance the world by ``dt`` s (finite, > 0) in ``params.substeps`` equal pymunk steps under the
        joint torques ``tau`` (N m), shape (n,), held over the step."""
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"ArmWorld.step: dt must be finite and > 0, got {dt}")
        torques = [*map(float, tau), 0.0]
        pairs = tuple(zip(self.links, map(sub, torques, torques[1:]), strict=True))  # link i: tau_i - tau_{i+1}
        h = dt / self._substeps
        space = self.space
        self._imp_x = self._imp_y = 0.0
        self._touched, self._state = False, None
        for _ in range(self._substeps):
            # pymunk clears body forces and torques after every step: reapply them.
            for body, torque in pairs:
                body.torque = torque
            space.step(h)
        self.time += dt
        self._in_contact = touched = self._touched
        self._force = (self._imp_x / dt, self._imp_y / dt) if touched else (0.0, 0.0)

    def body_state(self) -> tuple[float, ...]:
        """The bodies' absolute angles phi_i (rad) and angular rates (rad/s), base to tip: ``(*phi, *omega)``
        (:attr:`q` and :attr:`dq` are their differences, ``phi_i - phi_{i-1}`` with ``phi_0 = 0``)."""
        return (*(b.angle for b in self.links), *(b.angular_velocity for b in self.links))

    def body_stepper(self, dt: float) -> Callable[[Sequence[float]], tuple[float, ...]]:
        """A function doing :meth:`step` of dt (s) from the torque on each body (N m, ``tau_i - tau_{i+1}``,
        ``tau_{n+1} = 0``), returning ``(*body_state(), *contact_force, *tau_e)`` after it (the hybrid
        engine's plant, :func:`teleop.shared.core.kernel_engine.run_hybrid_engine`). The same pymunk
        steps as :meth:`step`, bit for bit (``tests/test_hybrid_engine.py``), but through pymunk's C
        functions (its properties and ``Space.step`` cost ~0.3-1 us a call: 7.5 us a step instead of
        12.4); the first step, and every step of a threaded space, goes through ``Space.step`` (pymunk
        checks the bodies at a space's first step).
        """
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"ArmWorld.body_stepper: dt must be finite and > 0, got {dt}")
        from pymunk._chipmunk import lib

        set_torque, space_step = lib.cpBodySetTorque, lib.cpSpaceStep
        get_angle, get_rate = lib.cpBodyGetAngle, lib.cpBodyGetAngularVelocity
        handles = tuple(b._body for b in self.links)
        space, c_space = self.space, self.space._space
        h = dt / self._substeps
        substeps = range(self._substeps)
        zeros = (0.0,) * self.n
        checked = [False]

        def step(torques: Sequence[float]) -> tuple[float, ...]:
            self._imp_x = self._imp_y = 0.0
            self._touched, self._state = False, None
            if len(torques) != len(handles):
                raise ValueError(f"ArmWorld.body_stepper: {len(handles)} torques needed, got {len(torques)}")
            fast = checked[0]
            for _ in substeps:
                for body, torque in zip(handles, torques, strict=False):  # checked above (strict costs ~1 us)
                    set_torque(body, torque)
                if fast:
                    space_step(c_space, h)
                else:
                    space.step(h)
            checked[0] = fast or not space.threaded
            self.time += dt
            self._in_contact = touched = self._touched
            force = self._force = (self._imp_x / dt, self._imp_y / dt) if touched else (0.0, 0.0)
            tau_e = self.tau_e if touched else zeros  # what tau_e is for a zero force
            return (*map(get_angle, handles), *map(get_rate, handles), *force, *tau_e)

        return step

    # -- read-back ------------------------------------------------------------------------

    def _joint_state(self) -> tuple[JointVec, JointVec]:
        """(q, dq) from the bodies' absolute angles and rates, read once per step (pymunk reads cost)."""
        state = self._state
        if state is None:
            angles = [0.0, *(b.angle for b in self.links)]
            rates = [0.0, *(b.angular_velocity for b in self.links)]
            state = self._state = (tuple(map(sub, angles[1:], angles)), tuple(map(sub, rates[1:], rates)))
        return state

    @property
    def q(self) -> JointVec:
        """Joint positions (rad): the angle of link 1, then each link's angle relative to the previous one."""
        return self._joint_state()[0]

    @property
    def dq(self) -> JointVec:
        """Joint velocities (rad/s)."""
        return self._joint_state()[1]

    @property
    def contact_force(self) -> Vec2:
        """Force of the wall on the end effector (N, world frame; x < 0 in contact), averaged over the
        last step; exactly ``(0.0, 0.0)`` without contact."""
        return self._force

    @property
    def in_contact(self) -> bool:
        """Whether the end effector touched the wall during the last step."""
        return self._in_contact

    @property
    def tau_e(self) -> JointVec:
        """Torque the arm exerts on the environment (N m): ``tau_e = -J(q)^T F`` (eq. 1), J of the circle's
        centre, F :attr:`contact_force`. The paper's definition leaves out the moment of friction on the
        rim, ``ee_radius * F_t`` (0.06 N m for 3 N at the default 2 cm radius)."""
        fx, fy = self._force
        if fx == 0.0 and fy == 0.0:
            return (0.0,) * self.n
        # J[:, k] = sum_{i >= k} l_i (-sin phi_i, cos phi_i), phi_i the body angles; tau_e = -J^T F
        out = [0.0] * self.n
        acc = 0.0
        for k in range(self.n - 1, -1, -1):
            a = self.links[k].angle
            acc += self.arm.length[k] * (-math.sin(a) * fx + math.cos(a) * fy)
            out[k] = -acc
        return tuple(out)
