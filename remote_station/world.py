"""The remote arm as a pymunk rigid-body world, with a wall for its end effector to meet.

The arm is the same n-link planar chain as :mod:`teleop.shared.model.chain` (Euler-Lagrange model),
built from n pymunk bodies and n pivot joints (:func:`build_chain`), so the remote side is simulated
by an independent physics engine rather than by the model its controller believes. Conventions are
those of :mod:`teleop.shared.model.chain`:

* Vertical plane, base frame = pymunk world frame: x horizontal, y up, base at the origin,
  gravity ``(0, -arm.gravity)`` (m/s^2).
* ``q_1`` is the angle of link 1 from the horizontal, ``q_i`` the angle of link i relative to
  link i-1 (rad). The pymunk body angles are ``phi_i = q_1 + ... + q_i``; all are continuous
  (never wrapped), so ``q`` read back here is continuous too.
* Joint torques ``tau`` (N m) act between adjacent bodies: ``tau_i`` on link i against link i-1
  (the fixed base for i = 1), so link i receives ``tau_i - tau_{i+1}``.
* Plant (docs/PAPER.md, eq. 1): ``M q'' + C q' + g = tau_r - tau_e`` with
  ``tau_e = -J(q)^T F``, where ``F`` is the force of the wall ON the end effector (N, world
  frame). :attr:`ArmWorld.tau_e` is that torque.

The wall (:class:`~teleop.shared.core.scenario.WallParams`, a scenario's ``[wall]``) is a plane
normal to x: its face is at ``x = wall.x`` and faces
-x; the wall occupies ``x >= wall.x`` for ``y_min <= y <= y_max``. It is modelled as a static box
(a solid slab ``_WALL_DEPTH`` deep behind the face) rather than a bare segment, so a fast end
effector can never tunnel through it and be pushed out on the far side. The end effector is a
circle of radius ``ee_radius`` centred on the tip of link n; it is the only collision shape of
the arm (the links carry no shapes, so they cannot collide with each other or with the wall).

Solver settings (the defaults of :class:`WorldParams`, chosen with the cross-validation and
contact tests in ``tests/test_world.py`` and the costs from ``tools/bench_world.py``):

* ``substeps = 2``: each :meth:`ArmWorld.step` (1 ms in the stations) is two pymunk steps of
  0.5 ms. pymunk integrates with semi-implicit Euler, first order in the step: against an RK4
  reference, free and torque-driven swings over 0.5 s stay within ~4 mrad with 1 substep,
  ~2 mrad with 2 and ~1 mrad with 4 (the test's bound is 10 mrad); over 10 s of free swing the
  energy stays within 0.25 % with 2 substeps (0.8 % with 1). A hard push (300 N) into the wall
  penetrates 3.1 mm at impact with 1 substep, 1.1 mm with 2, 0.15 mm with 4. A substep costs
  ~2.5 us free and ~4.5 us in contact (the post-solve callback that reads the impulse), so
  2 substeps keep a 1 ms world step under the 15 us budget with margin; 4 do not in contact.
* ``iterations = 10`` (pymunk's default): solver passes per substep. More passes changed the
  cross-validation error by less than 1e-6 rad (warm starting makes the two joints converge)
  and cost ~0.3 us per substep.
* Joint stiffness: pymunk's pivot joints are velocity-level constraints; the position error
  that integration leaves (the joint anchors drift apart along the circle a link turns on) is
  corrected by a bias velocity, a fraction ``1 - exp(-joint_error_rate * h)`` of the error per
  substep of length ``h`` (pymunk ``error_bias = exp(-joint_error_rate)``, the fraction of the
  error left after one second). pymunk's default, ``0.9**60``, i.e. a rate of 6.3/s, let the
  joints stretch by ~1-2 mm in fast swings and the stretched joints lost 4-12 % of the
  energy in 10 s of free swing. ``joint_error_rate = 500`` /s (22 % of the error per 0.5 ms
  substep) keeps the joint gaps to a few hundredths of a mm and the energy within 0.25 %; rates above
  ~745 /s underflow ``exp`` and mean full correction in every substep (still stable here).
  ``joint_max_bias`` (m/s) caps the correction speed; unbounded as in pymunk.
* Contact: ``collision_slop = 2e-4`` m is the overlap pymunk tolerates without pushing the
  shapes apart (its default 0.1 is meant for pixels: 10 cm here). A resting contact therefore
  sits at about ``collision_slop`` of penetration (so it never flickers on and off), and any
  larger overlap is removed at ``collision_error_rate = 50`` /s (pymunk default 6.3/s). pymunk
  removes overlap with separate "bias" velocities that do not feed the real ones, so a faster
  rate adds no energy.
* Friction and elasticity: pymunk multiplies the two shapes' coefficients, so the end
  effector shape has friction 1 and elasticity 1 and the wall's values are the effective ones.

Everything is deterministic: the same inputs give bit-identical states (no threads, no sleep,
no randomness).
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

__all__ = ["ArmWorld", "WallParams", "WorldParams", "build_chain"]

_EE_COLLISION_TYPE = 1
_WALL_COLLISION_TYPE = 2
_ARM_GROUP = 1  # shape filter group of the arm's shapes: they never collide with each other
_WALL_DEPTH = 10.0  # m, depth of the solid slab behind the wall face (far beyond any reach)


@dataclass(frozen=True, slots=True)
class WorldParams:
    """Settings of the pymunk world (see the module docstring for why these defaults)."""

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
    """Add the n links of ``arm`` at (q0, dq0) to ``space``: n bodies joined by n pivot joints (the
    first to the static base), no shapes. Returns (bodies, joints), base to tip.

    Link i has mass m_i and moment I_i about its centre at lc_i along the link; body i's angle is
    phi_i = q_1 + ... + q_i and its velocity is that of the chain moving at dq0. Each joint removes
    its position error at ``joint_error_rate`` (1/s; pymunk ``error_bias = exp(-rate)``).
    """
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
    """A pymunk world holding the n-link arm and (optionally) the wall.

    Args:
        arm: physical parameters; masses and moments are given to pymunk as they are (link i:
            mass ``m_i``, moment ``I_i`` about its centre of mass at ``lc_i`` along the link).
            Joint friction, if the model has any, is not simulated here.
        q0: initial joint positions (rad), shape (n,).
        dq0: initial joint velocities (rad/s), shape (n,); zero when omitted.
        params: world settings (keyword-only).

    After each :meth:`step`, :attr:`contact_force` is the force of the wall on the end
    effector averaged over the step (N, world frame), :attr:`in_contact` says whether pymunk
    had a contact between end effector and wall in any substep of the step, and
    :attr:`contact_point` (m, world frame) and :attr:`penetration` (m, >= 0) give the point of
    the wall nearest to the end-effector centre and the circle's overlap with the wall at the
    end of the step (None and 0 when not ``in_contact``).
    """

    __slots__ = (
        "arm",
        "params",
        "space",
        "links",
        "ee_shape",
        "wall_shape",
        "time",
        "n",
        "_tip",
        "_imp_x",
        "_imp_y",
        "_touched",
        "_force",
        "_in_contact",
        "_substeps",
        "_bodies",
        "_lengths",
        "_state",
    )

    def __init__(
        self,
        arm: ChainModel,
        q0: JointVec,
        dq0: JointVec | None = None,
        *,
        params: WorldParams | None = None,
    ) -> None:
        if params is None:
            params = WorldParams()
        n = arm.n
        if dq0 is None:
            dq0 = (0.0,) * n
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
        self._bodies = self.links
        self._lengths = arm.length
        self._state: tuple[JointVec, JointVec] | None = None  # (q, dq) of the current pose, read on demand

        tip_link = bodies[-1]
        self._tip = arm.length[-1] - arm.com[-1]  # end effector along link n from its centre of mass (m)
        ee = pymunk.Circle(tip_link, params.ee_radius, (self._tip, 0.0))
        ee.friction = 1.0  # pymunk multiplies coefficients: the wall's values are effective
        ee.elasticity = 1.0
        ee.collision_type = _EE_COLLISION_TYPE
        ee.filter = pymunk.ShapeFilter(group=_ARM_GROUP)
        self.ee_shape = ee
        space.add(ee)

        self.wall_shape: pymunk.Poly | None = None
        wall = params.wall
        if wall is not None:
            x0, x1 = wall.x, wall.x + _WALL_DEPTH
            box = [(x0, wall.y_min), (x1, wall.y_min), (x1, wall.y_max), (x0, wall.y_max)]
            shape = pymunk.Poly(space.static_body, box)
            shape.friction = wall.friction
            shape.elasticity = wall.elasticity
            shape.collision_type = _WALL_COLLISION_TYPE
            space.add(shape)
            self.wall_shape = shape
            space.on_collision(_EE_COLLISION_TYPE, _WALL_COLLISION_TYPE, post_solve=self._on_post_solve)

        self._substeps = params.substeps
        self._imp_x = 0.0
        self._imp_y = 0.0
        self._touched = False
        self._force: Vec2 = (0.0, 0.0)
        self._in_contact = False

    @property
    def link1(self) -> pymunk.Body:
        """The first link's body (next to the base)."""
        return self.links[0]

    @property
    def link2(self) -> pymunk.Body:
        """The second link's body (the last one of the paper's 2-link arm)."""
        return self.links[1]

    # -- simulation -----------------------------------------------------------------------

    def _on_post_solve(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        # The handler orders the shapes (end effector, wall); total_impulse is then the impulse
        # applied to the first shape's body: the wall's push on the end effector (world frame).
        impulse = arbiter.total_impulse
        self._imp_x += impulse.x
        self._imp_y += impulse.y
        self._touched = True

    def step(self, tau: JointVec, dt: float) -> None:
        """Advance the world by ``dt`` seconds in ``params.substeps`` equal pymunk steps.

        Args:
            tau: joint torques (N m), shape (n,), held constant over the step.
            dt: step length (s), finite and > 0.
        """
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"ArmWorld.step: dt must be finite and > 0, got {dt}")
        torques = [float(v) for v in tau]
        torques.append(0.0)
        pairs = tuple(zip(self._bodies, map(sub, torques, torques[1:]), strict=True))  # link i: tau_i - tau_{i+1}
        h = dt / self._substeps
        space = self.space
        self._imp_x = 0.0
        self._imp_y = 0.0
        self._touched = False
        self._state = None
        for _ in range(self._substeps):
            # pymunk clears body forces and torques after every step: reapply them.
            for body, torque in pairs:
                body.torque = torque
            space.step(h)
        self.time += dt
        if self._touched:
            self._force = (self._imp_x / dt, self._imp_y / dt)
            self._in_contact = True
        else:
            self._force = (0.0, 0.0)
            self._in_contact = False

    def body_state(self) -> tuple[float, ...]:
        """The bodies' absolute angles phi_i (rad) and angular rates (rad/s), base to tip: ``(*phi, *omega)``
        (:attr:`q` and :attr:`dq` are their differences, ``phi_i - phi_{i-1}`` with ``phi_0 = 0``)."""
        return (*(b.angle for b in self._bodies), *(b.angular_velocity for b in self._bodies))

    def body_stepper(self, dt: float) -> Callable[[Sequence[float]], tuple[float, ...]]:
        """A function doing :meth:`step` of dt (s) from the torque on each body (N m, ``tau_i -
        tau_{i+1}``, ``tau_{n+1} = 0``: what :meth:`step` applies for joint torques tau), returning
        ``(*body_state(), *contact_force, *tau_e)`` after it: for a caller that does those
        differences itself, stepping at a fixed dt at a high rate (the simulator's hybrid engine,
        :func:`teleop.shared.core.kernel_engine.run_hybrid_engine`).

        The same pymunk steps on the same values in the same order as :meth:`step`, so the same
        state bit for bit (``tests/test_hybrid_engine.py`` checks it, in contact too), and the
        world is left as :meth:`step` leaves it; but through pymunk's C functions directly
        (``pymunk._chipmunk.lib``): its Python properties and ``Space.step`` cost ~0.3-1 us a call
        each, most of a step here (measured: 7.5 us a step and read-back instead of 12.4). The
        first step goes through ``Space.step`` (pymunk checks the bodies at a space's first step),
        and so does every step of a threaded space.
        """
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"ArmWorld.body_stepper: dt must be finite and > 0, got {dt}")
        from pymunk._chipmunk import lib

        set_torque, space_step = lib.cpBodySetTorque, lib.cpSpaceStep
        get_angle, get_rate = lib.cpBodyGetAngle, lib.cpBodyGetAngularVelocity
        handles = tuple(b._body for b in self._bodies)
        space, c_space = self.space, self.space._space
        h = dt / self._substeps
        substeps = range(self._substeps)
        zeros = (0.0,) * self.n
        checked = [False]

        def step(torques: Sequence[float]) -> tuple[float, ...]:
            self._imp_x = 0.0
            self._imp_y = 0.0
            self._touched = False
            self._state = None
            if len(torques) != len(handles):
                raise ValueError(f"ArmWorld.body_stepper: {len(handles)} torques needed, got {len(torques)}")
            if checked[0]:
                for _ in substeps:
                    for body, torque in zip(handles, torques, strict=False):  # checked above (strict costs ~1 us)
                        set_torque(body, torque)
                    space_step(c_space, h)
            else:
                for _ in substeps:
                    for body, torque in zip(handles, torques, strict=False):
                        set_torque(body, torque)
                    space.step(h)
                checked[0] = not space.threaded
            self.time += dt
            if self._touched:
                force = self._force = (self._imp_x / dt, self._imp_y / dt)
                self._in_contact = True
                tau_e = self.tau_e
            else:
                force = self._force = (0.0, 0.0)
                self._in_contact = False
                tau_e = zeros  # what tau_e is for a zero force
            return (*map(get_angle, handles), *map(get_rate, handles), *force, *tau_e)

        return step

    def _contact_geometry(self) -> tuple[Vec2, float]:
        """Nearest point of the wall to the end-effector centre, and the circle's overlap (m).

        Computed on demand from the current pose rather than read from pymunk's contact point
        set in the callback (~3 us a call); on the flat face it is the point pymunk reports on
        the wall's surface.
        """
        wall = self.params.wall
        assert wall is not None  # contacts only exist when there is a wall
        cx, cy = self.ee_position
        r = self.params.ee_radius
        x0 = wall.x
        py = min(max(cy, wall.y_min), wall.y_max)
        if cx >= x0 and py == cy:  # centre inside the slab: the face is the nearest exit
            return (x0, cy), r + (cx - x0)
        px = min(max(cx, x0), x0 + _WALL_DEPTH)
        d = math.hypot(cx - px, cy - py)
        return (px, py), max(0.0, r - d)

    # -- read-back ------------------------------------------------------------------------

    def _joint_state(self) -> tuple[JointVec, JointVec]:
        """(q, dq) from the bodies' absolute angles and rates, read once per step (pymunk reads cost)."""
        state = self._state
        if state is None:
            angles = [0.0, *(b.angle for b in self._bodies)]
            rates = [0.0, *(b.angular_velocity for b in self._bodies)]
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
    def ee_position(self) -> Vec2:
        """Centre of the end-effector circle (m, world frame), from pymunk's pose of link n."""
        body = self._bodies[-1]
        p = body.position
        a = body.angle
        tip = self._tip
        return (p.x + tip * math.cos(a), p.y + tip * math.sin(a))

    @property
    def contact_force(self) -> Vec2:
        """Force of the wall on the end effector (N, world frame), averaged over the last step.

        Exactly ``(0.0, 0.0)`` when there was no contact during the step. In contact its x
        component is negative (the wall pushes toward -x).
        """
        return self._force

    @property
    def in_contact(self) -> bool:
        """Whether the end effector touched the wall during the last step."""
        return self._in_contact

    @property
    def contact_point(self) -> Vec2 | None:
        """Point of the wall nearest to the end-effector centre (m, world frame) at the end of
        the last step; None when not :attr:`in_contact`."""
        if not self._in_contact:
            return None
        return self._contact_geometry()[0]

    @property
    def penetration(self) -> float:
        """Overlap of the end-effector circle with the wall at the end of the last step
        (m, >= 0); 0 when not :attr:`in_contact`."""
        if not self._in_contact:
            return 0.0
        return self._contact_geometry()[1]

    @property
    def tau_e(self) -> JointVec:
        """Torque the arm exerts on the environment (N m): ``tau_e = -J(q)^T F`` (eq. 1).

        ``J`` is the Jacobian of the end-effector point (the circle's centre) and ``F`` is
        :attr:`contact_force`. The friction part of ``F`` acts on the circle's rim, ``ee_radius``
        from that point, so the true joint load also holds its moment ``ee_radius * F_t`` on
        both joints, which this (the paper's) definition leaves out: 0.06 N m for 3 N of
        friction at the default 2 cm radius, zero on a frictionless or purely normal contact.
        """
        fx, fy = self._force
        if fx == 0.0 and fy == 0.0:
            return (0.0,) * self.n
        # J[:, k] = sum_{i >= k} l_i (-sin phi_i, cos phi_i), phi_i the body angles; tau_e = -J^T F
        out = [0.0] * self.n
        acc = 0.0
        for k in range(self.n - 1, -1, -1):
            a = self._bodies[k].angle
            acc += self._lengths[k] * (-math.sin(a) * fx + math.cos(a) * fy)
            out[k] = -acc
        return tuple(out)
